"""ROS 2 node ``reference_publisher``: the scenario's level reference, latched.

Publishes ``reference_trajectory`` (trajectory_msgs/JointTrajectory, joint
"level", one point per breakpoint: positions[0] = level [m], time_from_start =
breakpoint time [s], header.stamp zero = "from receipt"; the level holds between
points) with transient-local durability, so a controller that starts later
still gets it. A single breakpoint is published as a constant ``setpoint``
(std_msgs/Float64) instead.
"""
from __future__ import annotations

from builtin_interfaces.msg import Duration
from rclpy.node import Node
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tank_mpc.reference import ReferenceProfile
from tank_plant.params import package_config, read_parameter_files
from tank_plant.ros.names import DEFAULT_NAMESPACE, LATCHED_QOS, Topics
from tank_plant.ros.parameters import declare_parameters
from tank_plant.table import Setting
from tank_plant.ros.runner import run_node
SPECS = [
    Setting("scenario.reference_times", "breakpoint times [s], increasing", read_only=True),
    Setting("scenario.reference_levels", "levels from each breakpoint on [m]", read_only=True),
]


def trajectory_message(profile: ReferenceProfile) -> JointTrajectory:
    msg = JointTrajectory(joint_names=["level"])
    for t, level in zip(profile.times, profile.levels):
        ns = int(round(t * 1e9))
        msg.points.append(JointTrajectoryPoint(
            positions=[level], time_from_start=Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)))
    return msg


class ReferencePublisher(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("reference_publisher", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        defaults = read_parameter_files([package_config("tank_bringup_scripts", "scenario.yaml")])
        values = declare_parameters(self, SPECS, defaults)
        profile = ReferenceProfile(values["scenario.reference_times"], values["scenario.reference_levels"])
        if len(profile.times) == 1:
            self.publisher = self.create_publisher(Float64, Topics.SETPOINT, LATCHED_QOS)
            self.publisher.publish(Float64(data=profile.levels[0]))
        else:
            self.publisher = self.create_publisher(JointTrajectory, Topics.REFERENCE_TRAJECTORY, LATCHED_QOS)
            self.publisher.publish(trajectory_message(profile))
        self.get_logger().info(f"reference: levels {profile.levels} m from t = {profile.times} s")


def main(args: list[str] | None = None) -> int:
    return run_node(ReferencePublisher, args)


if __name__ == "__main__":
    raise SystemExit(main())
