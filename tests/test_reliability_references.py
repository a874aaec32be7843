"""Bad references at the controller (a real process): a NaN setpoint, levels outside
[h_min, h_max], preview trajectories with unsorted or duplicate times, an empty one, one
with a point without a finite level. Each is clamped or rejected with a reason (a WARN
status on /diagnostics and a log line); a rejected one leaves the previous reference in
force; the controller keeps solving once a sample with bounded inputs.

The controller gets its state estimates from the test (:class:`FakeEstimator`, T_s = 0.2 s).
One controller serves the module's tests (it only ever receives references): each test starts
from the good setpoint in force for three samples.
"""
from __future__ import annotations

import math

import pytest
from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from support.fakes import FakeEstimator
from support.limits import MPC, WARN, assert_flows_safe
from support.probe import Probe
from support.processes import ros_environment, start_node, stop_all, wait_for
from tank_plant.ros.names import LATCHED_QOS

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

T_S = 0.2  # the controller's sample time in these tests [s]
GOOD = 0.6


def trajectory(points: list[tuple[float, list[float]]]) -> JointTrajectory:
    msg = JointTrajectory(joint_names=["level"])
    for t, positions in points:
        ns = int(round(t * 1e9))
        msg.points.append(JointTrajectoryPoint(positions=positions,
                                               time_from_start=Duration(sec=ns // 10**9, nanosec=ns % 10**9)))
    return msg


class ControllerRig:
    def __init__(self, env, logdir) -> None:
        self.controller = start_node("controller", env, logdir, {"sample_time": T_S, "estimate_wait": 0.08,
                                                                 "estimate_timeout": 0.8})
        self.probe = self.estimator = None
        try:
            self.probe = Probe(env)
            self.probe.subscribe("/diagnostics", DiagnosticArray)
            self.estimator = FakeEstimator(self.probe, T_S)
            self.setpoint = self.probe.publisher("/tank/setpoint", Float64, LATCHED_QOS)
            self.trajectory = self.probe.publisher("/tank/reference_trajectory", JointTrajectory, LATCHED_QOS)
            wait_for(lambda: self.estimator.connected() and self.setpoint.get_subscription_count() > 0
                     and self.trajectory.get_subscription_count() > 0, 60, "the controller to connect")
            self.estimator.start()
            self.reset()
        except BaseException:
            self.close()
            raise

    def reset(self) -> None:
        """The good setpoint in force (for three samples)."""
        self.setpoint.publish(Float64(data=GOOD))
        self.wait_reference(GOOD)

    def statuses(self, since=0.0):
        return self.probe.statuses("/tank/controller", since)

    def samples(self, since=0.0):
        return [s for s in self.statuses(since) if "t_s" in s]

    def wait_reference(self, value: float, samples: int = 3) -> None:
        """``samples`` consecutive controller samples with reference ``value``."""
        def done():
            tail = self.samples()[-samples:]
            return len(tail) == samples and all(abs(float(s["reference_m"]) - value) < 1e-12 for s in tail)
        wait_for(done, 20, f"{samples} samples with reference {value}")

    def send_bad(self, publish, reason: str, keep: float) -> None:
        """Publish a bad reference; expect a WARN status containing ``reason`` and then
        samples with reference ``keep``."""
        before = len(self.statuses())
        publish()
        wait_for(lambda: any(reason in s["message"] for s in self.statuses()[before:]), 10,
                 f"a status '{reason}'")
        status = next(s for s in self.statuses()[before:] if reason in s["message"])
        assert status["level"] == WARN, status
        n = len(self.samples())
        wait_for(lambda: len(self.samples()) >= n + 5, 10, "five more samples")
        assert all(abs(float(s["reference_m"]) - keep) < 1e-12 for s in self.samples()[n:]), \
            [s["reference_m"] for s in self.samples()[n:]]

    def check(self) -> None:
        assert self.controller.alive(), self.controller.output()[-2000:]
        assert_flows_safe(self.estimator.commands, initial=self.estimator.initial_flow)
        solved = [s["status"] for s in self.samples() if s["reference_source"] != "none"]
        assert solved and all(status == "optimal" for status in solved), solved

    def close(self) -> None:
        try:
            if self.estimator is not None:
                self.estimator.stop()
            if self.probe is not None:
                self.probe.close()
        finally:
            stop_all([self.controller])


@pytest.fixture(scope="module")
def controller_rig(tmp_path_factory):
    r = ControllerRig(ros_environment(), tmp_path_factory.mktemp("references"))
    yield r
    r.close()


@pytest.fixture
def rig(controller_rig):
    controller_rig.reset()
    return controller_rig


def test_non_finite_setpoint_rejected(rig):
    for bad in (math.nan, math.inf, -math.inf):
        rig.send_bad(lambda: rig.setpoint.publish(Float64(data=bad)), "not a finite number", keep=GOOD)
    assert "rejected setpoint nan" in rig.controller.output()
    rig.check()


def test_setpoint_outside_level_bounds_clamped(rig):
    rig.send_bad(lambda: rig.setpoint.publish(Float64(data=MPC.h_max + 0.5)), "clipped into the level bounds",
                 keep=MPC.h_max)
    rig.send_bad(lambda: rig.setpoint.publish(Float64(data=MPC.h_min - 1.0)), "clipped into the level bounds",
                 keep=MPC.h_min)
    rig.check()


def test_trajectory_with_unsorted_times_rejected(rig):
    rig.send_bad(lambda: rig.trajectory.publish(trajectory([(0.0, [0.5]), (10.0, [0.7]), (5.0, [0.9])])),
                 "strictly increasing", keep=GOOD)
    rig.check()


def test_trajectory_with_duplicate_times_rejected(rig):
    rig.send_bad(lambda: rig.trajectory.publish(trajectory([(0.0, [0.5]), (5.0, [0.7]), (5.0, [0.9])])),
                 "strictly increasing", keep=GOOD)
    rig.check()


def test_empty_trajectory_rejected(rig):
    rig.send_bad(lambda: rig.trajectory.publish(trajectory([])), "it has no points", keep=GOOD)
    rig.check()


def test_trajectory_with_a_bad_point_rejected(rig):
    """A point whose level is NaN, or a point without positions at all."""
    rig.send_bad(lambda: rig.trajectory.publish(trajectory([(0.0, [0.5]), (5.0, [math.nan])])),
                 "without a finite positions[0]", keep=GOOD)
    rig.send_bad(lambda: rig.trajectory.publish(trajectory([(0.0, [0.5]), (5.0, [])])),
                 "without a finite positions[0]", keep=GOOD)
    # a good trajectory after the bad ones is taken, clipped where it leaves the bounds
    rig.send_bad(lambda: rig.trajectory.publish(trajectory([(0.0, [MPC.h_max + 0.7]), (3600.0, [0.5])])),
                 "clipped into the level bounds", keep=MPC.h_max)
    rig.check()
