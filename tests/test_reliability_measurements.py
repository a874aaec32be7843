"""Bad measurements on /tank/level: the estimator and the controller (real processes) keep
running, never command an unsafe inlet flow, go stale and safe, and recover by themselves.

The test plays the plant (:class:`FakePlant`, the plant node's own process model) on wall
time with a short sample time (T_s = 0.2 s; ``stale_after`` = ``estimate_timeout`` = 0.8 s,
four samples), so it can send what a plant never sends: NaN, +-inf, negative levels,
levels above h_max, a burst of 10 000 messages in 1 s, or nothing at all.

The seven bad-data cases run at the same time, each in its own ROS domain (one rig each,
started together, their plants started together once every rig is connected): the cases
only watch their own rig, so each test judges its case's records.
"""
from __future__ import annotations

import math
import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from support.fakes import FakePlant
from support.limits import DQ_MAX, ERROR, H_MAX, OK, TOL, assert_flows_safe, steady_flow
from support.probe import Probe
from support.processes import SUPPORT, NodeProcess, ros_environment, start_node, stop_all, wait_for
from tank_plant.ros.names import LATCHED_QOS

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

T_S = 0.2  # the sample time of this test's nodes and fake plant [s]
STALE = 0.8  # = 4 samples
WARMUP, WINDOW, AFTER = 8, 10, 12  # samples: before, during and after the bad data
SETPOINT = 0.8  # from h(0) = h_L: the tank is filling (a transient) while the bad data comes


class Rig:
    """Estimator + controller processes, the test's probe and its fake plant."""

    def __init__(self, env, logdir, measure=None, silent=None) -> None:
        """Start the processes and the probe; :meth:`connect` waits for them, then
        ``plant.start()`` starts the samples."""
        timing = {"sample_time": T_S}
        logdir.mkdir(parents=True, exist_ok=True)
        self.estimator = self.controller = self.probe = None
        try:
            self.estimator = start_node("estimator", env, logdir, {**timing, "stale_after": STALE, "input_wait": 0.08})
            self.controller = start_node("controller", env, logdir,
                                         {**timing, "estimate_timeout": STALE, "estimate_wait": 0.08})
            self.probe = Probe(env)
            self.probe.subscribe("/diagnostics", DiagnosticArray)
            self.probe.subscribe("/tank/state_estimate", JointState)
            self.plant = FakePlant(self.probe, T_S, measure=measure, silent=silent)
            self.setpoint = self.probe.publisher("/tank/setpoint", Float64, LATCHED_QOS)
            self.setpoint.publish(Float64(data=SETPOINT))
        except BaseException:
            self.close()
            raise

    def connect(self) -> None:
        wait_for(lambda: self.plant.connected() and self.probe.subscriptions["/tank/inlet_flow"].get_publisher_count() > 0,
                 60, "the estimator and the controller to connect")
        wait_for(lambda: any(s.get("reference_source") == "setpoint" for s in self.probe.statuses("/tank/controller")),
                 30, "the controller to take the setpoint")

    def processes(self) -> list[NodeProcess]:
        return [p for p in (self.controller, self.estimator) if p is not None]

    def close_probe(self) -> None:
        if self.probe is not None:
            self.plant.stop()
            self.probe.close()

    def close(self) -> None:
        try:
            self.close_probe()
        finally:
            stop_all(self.processes())

    def controller_samples(self, since=0.0):
        return [s for s in self.probe.statuses("/tank/controller", since) if "t_s" in s]

    def estimator_status(self, since=0.0):
        return self.probe.statuses("/tank/estimator", since)

    def assert_running_and_safe(self) -> None:
        assert self.estimator.alive(), self.estimator.output()[-2000:]
        assert self.controller.alive(), self.controller.output()[-2000:]
        assert_flows_safe(self.plant.commands, initial=steady_flow(self.plant.h0))
        for msg in self.probe.messages("/tank/state_estimate"):
            assert all(math.isfinite(v) for v in msg.position), msg
            values = dict(zip(msg.name, msg.position))
            assert 0.0 <= values["nonlinear.level"] <= H_MAX and 0.0 <= values["linear.level"] <= H_MAX


@pytest.fixture
def rig_factory(ros_env, tmp_path):
    rigs = []

    def make(**kw) -> Rig:
        rigs.append(Rig(ros_env, tmp_path, **kw))
        rigs[-1].connect()
        rigs[-1].plant.start()
        return rigs[-1]

    yield make
    for r in rigs:
        r.close()


BAD_VALUES = {"nan": math.nan, "+inf": math.inf, "-inf": -math.inf, "negative": -0.3, "above_h_max": H_MAX + 0.5}
CASES = [*BAD_VALUES, "no_level", "silent"]


def _in_window(k: int) -> bool:
    return WARMUP <= k < WARMUP + WINDOW


def _case_plant(case: str) -> dict:
    """What the fake plant of ``case`` sends: ``measure`` and ``silent`` of :class:`FakePlant`."""
    if case == "silent":
        return {"silent": _in_window}
    bad = BAD_VALUES.get(case)
    return {"measure": lambda k, h: ([] if bad is None else [bad]) if _in_window(k) else [h]}


@pytest.fixture(scope="module")
def case_rigs(tmp_path_factory):
    """Every case's rig, run to its end at the same time: {case: rig}."""
    logdir = tmp_path_factory.mktemp("measurements")
    rigs: dict[str, Rig] = {}
    try:
        for case in CASES:
            rigs[case] = Rig(ros_environment(), logdir / case, **_case_plant(case))
        for rig in rigs.values():
            rig.connect()
        for rig in rigs.values():
            rig.plant.start()
        wait_for(lambda: all(r.plant.k >= WARMUP + WINDOW + AFTER for r in rigs.values()), 60, "the samples of the cases")
        for rig in rigs.values():
            rig.plant.stop()
        wait_for(lambda: all(any(float(s["measurements"]) >= WARMUP + AFTER - 2 for s in r.estimator_status())
                             for r in rigs.values()), 5, "the estimators' diagnostics after the cases")
        yield rigs
    finally:  # the probes in the reverse order of their start (each restores the environment it found)
        try:
            for rig in reversed(list(rigs.values())):
                rig.close_probe()
        finally:
            stop_all([p for rig in rigs.values() for p in rig.processes()])


@pytest.mark.parametrize("case", CASES)
def test_bad_or_missing_measurements(case_rigs, case):
    """NaN, +-inf, negative, above h_max, or no level (valve still reporting its flow), or a
    silent plant, for WINDOW samples (2 s > stale_after): impossible values rejected and
    counted, the last good estimate kept (nothing published), stale -> the controller goes
    ERROR and moves its input at the rate limit to the flow that holds the reference, then
    both recover by themselves."""
    bad = BAD_VALUES.get(case)
    rig = case_rigs[case]
    plant = rig.plant
    rig.assert_running_and_safe()

    t_bad, t_good = plant.sample_walls[WARMUP], plant.sample_walls[WARMUP + WINDOW]
    # The last good estimate is kept: nothing is published while the data is bad.
    published = [r for r in rig.probe.received("/tank/state_estimate") if t_bad + 0.1 < r.wall < t_good - 0.02]
    assert published == [], f"{len(published)} estimates published from bad or missing data"

    # Rejected and counted (throttled warning), or none rejected when nothing came.
    last = rig.estimator_status()[-1]
    expected_rejected = WINDOW if bad is not None else 0
    assert int(last["rejected_measurements"]) == expected_rejected, last
    if case != "silent":  # the samples were predicted with their applied flows
        assert int(last["predicted_samples"]) == WINDOW, last
    warnings = rig.estimator.output().count("rejected measured level")
    if bad is not None:
        assert 1 <= warnings <= WINDOW * T_S + 2, f"{warnings} warnings: not throttled to one a second"

    # Stale: the estimator says so (ERROR), the controller reports ERROR and holds a safe input.
    stale = [s for s in rig.estimator_status(t_bad) if s["stale"] == "True" and s["wall"] < t_good + 0.1]
    assert stale and stale[0]["level"] == ERROR, rig.estimator_status(t_bad)
    window = [s for s in rig.controller_samples(t_bad) if s["wall"] < t_good]
    errors = [s for s in window if s["level"] == ERROR]
    assert len(errors) >= 3 and all(s["message"] == "safe input: estimate stale" for s in errors), \
        [(s["level"], s["message"]) for s in window]
    d = float(errors[-1]["disturbance_estimate_m3s"])
    target = steady_flow(SETPOINT) - d  # the open-loop flow that holds the reference
    flows = [float(s["inlet_flow_m3s"]) for s in errors]
    steps = [b - a for a, b in zip(flows, flows[1:])]
    assert all(abs(s) <= DQ_MAX + TOL for s in steps) and abs(flows[-1] - target) < 1e-6, (flows, target)

    # Recovery by itself: fresh estimates, OK diagnostics, the estimate on the true level again.
    after = rig.controller_samples(t_good + 3 * T_S)
    assert after and all(s["level"] == OK and s["message"] == "optimal" for s in after), \
        [(s["level"], s["message"]) for s in after]
    assert any(s["stale"] == "False" and s["level"] == OK for s in rig.estimator_status(t_good + 1.0))
    final = rig.probe.messages("/tank/state_estimate")[-1]
    h_hat, d_hat = final.position[0], final.position[1]
    assert abs(h_hat - plant.true_levels[-1]) < 0.01 and abs(d_hat) < 0.005, (h_hat, plant.true_levels[-1], d_hat)
    if case != "silent":
        # the samples without a usable level were predicted with their flows, so the level
        # change over the gap is not mistaken for a disturbance (without: |d^| ~ 0.05 m^3/s)
        d_after = [abs(m.position[1]) for m in rig.probe.messages("/tank/state_estimate", t_good - 0.02)]
        assert max(d_after) < 0.005, max(d_after)
    # (silent: nothing says what happened over the gap; d^ takes the change and re-converges)


def test_burst_of_10000_measurements_in_one_second(rig_factory, ros_env, tmp_path):
    """10 000 valid levels in 1 s on top of the plant's: the estimator uses at most one per
    applied flow (the others superseded and counted), the controller still solves once a
    sample, the estimate is not dragged off, and nothing unsafe is commanded."""
    rig = rig_factory()
    plant = rig.plant
    wait_for(lambda: plant.k >= WARMUP, 60, "the warm-up")
    burst = NodeProcess([sys.executable, str(SUPPORT / "burst.py"), "/tank/level", "10000", "1.0", repr(plant.level)],
                        ros_env, tmp_path / "burst.log", capture=True)
    try:
        wait_for(lambda: "burst start" in burst.lines, 30, "the burst to start")
        k0, t0 = plant.k, time.monotonic()
        wait_for(lambda: any(line.startswith("burst done") for line in burst.lines), 30, "the burst to end")
        elapsed = float(next(line for line in burst.lines if line.startswith("burst done")).split()[-1])
        assert elapsed < 2.0, f"the burst took {elapsed} s"
        k1 = plant.k
    finally:
        burst.stop()
    wait_for(lambda: plant.k >= k1 + AFTER, 60, "the samples after the burst")
    plant.stop()
    n = len(rig.estimator_status())
    wait_for(lambda: len(rig.estimator_status()) > n, 5, "the estimator's next status (1 Hz)")
    rig.assert_running_and_safe()

    during = [s for s in rig.controller_samples(t0) if s["wall"] <= t0 + (k1 - k0 + 1) * T_S]
    assert len(during) <= k1 - k0 + 2, f"{len(during)} controller samples in {k1 - k0} plant samples"
    last = rig.estimator_status()[-1]
    assert int(last["superseded_measurements"]) > 0, last
    # at most one update per applied flow (plus the last of the burst, after input_wait)
    assert int(last["measurements"]) <= plant.k + 2, last
    assert int(last["rejected_measurements"]) == 0, last
    after = [s for s in rig.controller_samples(plant.sample_walls[k1 + 3]) if s["wall"] < plant.sample_walls[-1]]
    assert after and all(s["level"] == OK for s in after), [(s["level"], s["message"]) for s in after]
    final = rig.probe.messages("/tank/state_estimate")[-1]
    h_hat, d_hat = final.position[0], final.position[1]
    assert abs(h_hat - plant.true_levels[-1]) < 0.01 and abs(d_hat) < 0.005, (h_hat, plant.true_levels[-1], d_hat)
