"""The fleet's watcher subscribes best effort: the loop's reliable writers then keep no
reliability state for it (no heartbeats, acknowledgements or repairs to the watcher's
process), which at 700 tanks cost about a core of the 2 (docs/fleet.md), and a reliable
publisher still matches it. Pure: QoS objects and rclpy's compatibility check, no node."""
from __future__ import annotations

from rclpy.qos import QoSCompatibility, ReliabilityPolicy, qos_check_compatible

from tank_bringup_scripts.fleet import watch_qos
from tank_plant.ros.names import DATA_QOS


def test_watcher_subscribes_best_effort():
    qos = watch_qos()
    assert qos.reliability == ReliabilityPolicy.BEST_EFFORT
    assert (qos.history, qos.depth, qos.durability) == (DATA_QOS.history, DATA_QOS.depth, DATA_QOS.durability)


def test_the_loops_publishers_match_the_watcher():
    compatibility, reason = qos_check_compatible(DATA_QOS, watch_qos())
    assert compatibility != QoSCompatibility.ERROR, reason
