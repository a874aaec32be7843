"""Every sample's flow on time, whatever the controller accepts or receives (real time,
T_s = 2 s, separate node processes): a horizon of 400 samples (served by fatrop within the
time budget), and a hostile reference client (one 100 000-point trajectory, then about
15 000 setpoints a second: NaN, +-inf, out of range, valid; the trajectory again every
4 s). "On time": the flow of each
sample reaches the test's probe within T_s/2 of that sample's measured level, and no
sample goes without a flow."""
from __future__ import annotations

import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64

from support.limits import Q_MAX, Q_MIN, T_S
from support.probe import Probe
from support.processes import SUPPORT, NodeProcess, stop_all, wait_for
from support.stacks import start_stack

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

NS = "/tank"
DEADLINE = T_S / 2  # [s] from a sample's level to its flow
FLOOD_POINTS, FLOOD_RATE, FLOOD_SECONDS = 100_000, 15_000.0, 12.0


def latencies(probe: Probe, since: float, until: float) -> list[float | None]:
    """For each level received in [since, until): the time [s] until the first flow after it
    (before the next level), None if no flow came."""
    levels = [r.wall for r in probe.received(f"{NS}/level") if since <= r.wall < until]
    flows = [r.wall for r in probe.received(f"{NS}/inlet_flow")]
    out = []
    for k, t in enumerate(levels):
        t_next = levels[k + 1] if k + 1 < len(levels) else t + T_S
        after = [f for f in flows if t <= f < t_next]
        out.append(after[0] - t if after else None)
    return out


def timeline(probe: Probe, since: float, until: float) -> str:
    """The receipt times [s from ``since``] of the levels and the flows in [since - T_s, until + T_s),
    for the message of a failed assertion."""
    def times(topic):
        return [round(r.wall - since, 3) for r in probe.received(f"{NS}/{topic}") if since - T_S <= r.wall < until + T_S]
    return f"levels at {times('level')}, flows at {times('inlet_flow')}"


def realtime_stack(env, logdir, controller=None):
    probe = Probe(env)
    probe.subscribe(f"{NS}/level", Float64)
    probe.subscribe(f"{NS}/inlet_flow", Float64)
    probe.subscribe("/diagnostics", DiagnosticArray)

    def connected(processes):
        def ready():
            for p in processes:
                assert p.alive(), p.output()[-3000:]
            return probe.subscriptions[f"{NS}/inlet_flow"].get_publisher_count() > 0
        wait_for(ready, 90, "the controller")

    try:
        stack = start_stack(env, logdir, NS, clock_mode="realtime", controller=controller, before_plant=connected)
    except BaseException:
        probe.close()
        raise
    return probe, stack


def controller_statuses(probe: Probe) -> list[dict]:
    return [s for s in probe.statuses(f"{NS}/controller") if "t_s" in s]


def test_horizon_400_every_flow_on_time(ros_env, tmp_path):
    probe, stack = realtime_stack(ros_env, tmp_path, controller={"mpc.horizon": 400})
    try:
        wait_for(lambda: len(probe.received(f"{NS}/inlet_flow")) >= 2, 60, "the first flows")
        start = probe.received(f"{NS}/inlet_flow")[1].wall
        wait_for(lambda: time.monotonic() > start + 6 * T_S + 0.5, 6 * T_S + 10, "six more samples")
        assert all(p.alive() for p in stack), [p.output()[-2000:] for p in stack if not p.alive()]
        delays = latencies(probe, start, start + 6 * T_S)
        seen = timeline(probe, start, start + 6 * T_S)
        statuses = controller_statuses(probe)
    finally:
        probe.close()
        stop_all(stack)
    print(f"N = 400: level-to-flow delays {[None if d is None else round(d * 1e3, 1) for d in delays]} ms")
    assert len(delays) >= 5 and all(d is not None and d <= DEADLINE for d in delays), f"{delays}; {seen}"
    assert statuses and all(s["solver_status"].startswith("fatrop") for s in statuses[-5:]), statuses[-5:]
    assert all(s["status"] == "optimal" for s in statuses[-5:]), statuses[-5:]


def test_flood_of_references_every_flow_on_time(ros_env, tmp_path):
    probe, stack = realtime_stack(ros_env, tmp_path)
    flood = None
    try:
        wait_for(lambda: len(probe.received(f"{NS}/inlet_flow")) >= 2, 60, "the first flows")
        flood = NodeProcess([sys.executable, str(SUPPORT / "flood.py"), NS, str(FLOOD_POINTS), str(FLOOD_RATE),
                             str(FLOOD_SECONDS)], ros_env, tmp_path / "flood.log", capture=True)
        wait_for(lambda: "flood start" in flood.lines, 30, "the flood to start")
        start = time.monotonic()
        assert flood.wait(FLOOD_SECONDS + 30) == 0, flood.output()[-2000:]
        end = time.monotonic()
        assert all(p.alive() for p in stack), [p.output()[-2000:] for p in stack if not p.alive()]
        delays = latencies(probe, start, end)
        seen = timeline(probe, start, end)
        flows = [m.data for m in probe.messages(f"{NS}/inlet_flow")]
        statuses = probe.statuses(f"{NS}/controller")
    finally:
        if flood is not None:
            flood.stop()
        probe.close()
        stop_all(stack)
    done = next(line for line in flood.lines if line.startswith("flood done"))
    sent, elapsed = int(done.split()[2]), float(done.split()[3])
    print(f"flood: {sent} setpoints in {elapsed:.1f} s after a {FLOOD_POINTS}-point trajectory; level-to-flow "
          f"delays {[None if d is None else round(d * 1e3, 1) for d in delays]} ms")
    # at least half the rate asked for (the flooder shares 2 cores with the stack)
    assert sent >= 0.5 * FLOOD_RATE * FLOOD_SECONDS, "the flood was not a flood: the test tests nothing"
    assert len(delays) >= FLOOD_SECONDS / T_S - 1 and all(d is not None and d <= DEADLINE for d in delays), \
        f"{delays}; {seen}"
    assert all(Q_MIN <= u <= Q_MAX for u in flows)
    # the trajectory never took effect (refused unread: more than 10 000 points), and the bad
    # setpoints were counted; the log's rejections are throttled to one a second, so the
    # flood's may hide the trajectory's
    assert not any(s.get("reference_source") == f"trajectory ({FLOOD_POINTS} points)" for s in statuses)
    assert max(int(s.get("references_rejected", 0)) for s in statuses) > 0
