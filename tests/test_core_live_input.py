"""Core of the live server, without a server: the ros2msg schema text (decoded by an independent
decoder, mcap-ros2-support, against rclpy's serialization) and the policy on client input
(topics, schemas, sizes, rates, levels)."""
import math

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap_ros2._dynamic import generate_dynamic
from rclpy.serialization import serialize_message
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tank_bringup_scripts.client_input import BURST, RATE, RateLimit, advertised_command, check_levels, check_size
from tank_bringup_scripts.ros2msg import DELIMITER, message_file_text, schema_text
from tank_plant.ros.names import STACK_TOPICS

NAMESPACES = ["/tank"]


@pytest.mark.parametrize("type_name", sorted({t for _, t, _ in STACK_TOPICS}))
def test_schema_text_of_every_bridged_type_decodes(type_name):
    text = schema_text(type_name)
    assert text.startswith(message_file_text(type_name))
    names = [line[5:] for line in text.splitlines() if line.startswith("MSG: ")]
    assert len(names) == len(set(names))  # each dependency once
    assert text.count(DELIMITER) == len(names)
    generate_dynamic(type_name, text)  # parses


def test_schema_text_decodes_what_rclpy_serializes():
    msg = DiagnosticArray(status=[DiagnosticStatus(level=b"\x01", name="/tank/controller", message="fallback",
                                                   values=[KeyValue(key="t_s", value="2.0")])])
    msg.header.stamp.sec = 7
    decoded = generate_dynamic("diagnostic_msgs/msg/DiagnosticArray", schema_text(
        "diagnostic_msgs/msg/DiagnosticArray"))["diagnostic_msgs/msg/DiagnosticArray"](serialize_message(msg))
    assert decoded.header.stamp.sec == 7
    assert (decoded.status[0].name, decoded.status[0].values[0].value, decoded.status[0].level) == (
        "/tank/controller", "2.0", 1)
    traj = JointTrajectory(joint_names=["level"], points=[JointTrajectoryPoint(positions=[1.25])])
    decoded = generate_dynamic("trajectory_msgs/msg/JointTrajectory", schema_text(
        "trajectory_msgs/msg/JointTrajectory"))["trajectory_msgs/msg/JointTrajectory"](serialize_message(traj))
    assert list(decoded.points[0].positions) == [1.25]


def test_unknown_type_named():
    with pytest.raises(FileNotFoundError, match="no .msg file of std_msgs/msg/Nope"):
        schema_text("std_msgs/msg/Nope")
    with pytest.raises(ValueError, match="not a message type name"):
        schema_text("nope")


def test_advertisements():
    ns, command = advertised_command("/tank/setpoint", "cdr", "std_msgs/msg/Float64", NAMESPACES)
    assert (ns, command.topic) == ("/tank", "setpoint")
    assert advertised_command("/tank/reference_trajectory", "cdr", "trajectory_msgs/JointTrajectory", NAMESPACES)
    for topic, encoding, schema, reason in [
            ("/tank/inlet_flow", "cdr", "std_msgs/msg/Float64", "may publish only /tank/setpoint"),
            ("/tank2/setpoint", "cdr", "std_msgs/msg/Float64", "may publish only"),
            ("/tank/setpoint", "json", "std_msgs/msg/Float64", "encoding 'json'"),
            ("/tank/setpoint", "cdr", "std_msgs/msg/String", "schema 'std_msgs/msg/String'")]:
        with pytest.raises(ValueError, match=reason):
            advertised_command(topic, encoding, schema, NAMESPACES)


def test_sizes_and_levels():
    _, setpoint = advertised_command("/tank/setpoint", "cdr", "std_msgs/msg/Float64", NAMESPACES)
    check_size(setpoint, 12)
    with pytest.raises(ValueError, match="10485760 bytes"):
        check_size(setpoint, 10 * 1024 * 1024)
    check_levels([0.0, 1.2, 2.0], 0.0, 2.0, "setpoint")
    for bad in (math.nan, math.inf, -0.1, 2.1):
        with pytest.raises(ValueError, match="finite number in"):
            check_levels([bad], 0.0, 2.0, "setpoint")


def test_rate_limit_lets_a_flood_through_only_at_its_rate():
    limit = RateLimit()
    allowed = sum(limit.allow(i / 10_000) for i in range(10_000))  # 10 000 messages in one second
    assert allowed <= BURST + RATE + 1
    assert limit.allow(10.0)  # quiet for a while: allowed again
