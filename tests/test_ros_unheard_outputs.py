"""Monitoring outputs that no one subscribes to are not published (tank_plant.ros.outputs),
and go out as before from the moment someone does.

One tank composed in one process (accelerated, 10x): while only the loop's own topics
have subscribers, true_level, level_estimate, disturbance_estimate, predicted_level and
the nodes' /diagnostics statuses are not published. A subscriber that comes later sees
it in the publication sequence numbers of the first messages it gets: each of those
publishers has published hardly anything before (on the old code, one message per sample
so far), and from then on they come every sample (every STATUS_PERIOD for the estimator).
"""
from __future__ import annotations

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory

from support.probe import Probe
from support.processes import stop_all, wait_for
from support.stacks import start_composed
from tank_plant.ros.delivery import WithMessageInfo
from tank_plant.ros.names import DATA_QOS

pytestmark = pytest.mark.ros

#: Samples the stack runs with no one on the monitoring topics before the late subscriber comes.
UNHEARD_SAMPLES = 15
#: Publications allowed before the late subscriber's first message (the publisher's matched
#: count and the subscriber's may disagree for a message or two around the match).
SLACK = 3
MONITORING = {"/tank/true_level": Float64, "/tank/level_estimate": Float64, "/tank/disturbance_estimate": Float64,
              "/tank/predicted_level": JointTrajectory, "/diagnostics": DiagnosticArray}
STATUS_NAMES = ("/tank/plant", "/tank/estimator", "/tank/controller")


def test_unheard_outputs_are_not_published(ros_env, tmp_path):
    probe = Probe(ros_env)
    stack = start_composed(ros_env, tmp_path)
    try:
        probe.subscribe("/tank/inlet_flow", Float64)
        wait_for(lambda: probe.count("/tank/inlet_flow") >= UNHEARD_SAMPLES, 60, f"{UNHEARD_SAMPLES} flows")
        sequence: dict[str, list[int]] = {}  # per publisher (topic, or status name on /diagnostics)

        def record(topic):
            def on_message(msg, info):
                key = msg.status[0].name if topic == "/diagnostics" else topic
                with probe.lock:
                    sequence.setdefault(key, []).append(info["publication_sequence_number"])
            return WithMessageInfo(on_message)

        for topic, msg_type in MONITORING.items():
            probe.node.create_subscription(msg_type, topic, record(topic), DATA_QOS)
        keys = [t for t in MONITORING if t != "/diagnostics"] + list(STATUS_NAMES)
        wait_for(lambda: all(len(sequence.get(k, [])) >= 3 for k in keys), 30,
                 f"3 messages of each of {keys}")
        assert probe.count("/tank/inlet_flow") >= UNHEARD_SAMPLES
        with probe.lock:
            first = {k: sequence[k][0] for k in keys}
        assert all(n <= SLACK for n in first.values()), \
            f"published before anyone subscribed ({UNHEARD_SAMPLES}+ samples ran): {first}"
    finally:
        probe.close()
        stop_all([stack])
