"""Bad commands at the plant (a real process, lockstep): the test plays the controller (the
plant takes its commands with ``command_sources: any``) and answers each sample's level with
a command from a schedule. Non-finite commands are
ignored (the valve holds the last valid one), out-of-range ones clamped into [q_min, q_max],
both counted on /diagnostics; no valid command for ``command_timeout`` drives the valve to
``failsafe_flow`` until a valid command comes again.
"""
from __future__ import annotations

import math

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from support.limits import H_MAX, Q_MAX, Q_MIN, T_S, WARN
from support.probe import Probe
from support.processes import start_node, stop_all, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

SKIP = object()  # no command for this sample
#: lockstep.step_timeout [wall s]: how long the plant waits for the test's answer to a sample.
#: Long enough for an answer from a loaded machine (a late answer would be applied a sample
#: late); a sample the test skips costs this long.
ANSWER_TIMEOUT = 5.0
SKIP_TIMEOUT = 1.0


def run_plant(env, logdir, schedule: list, **params) -> tuple[list[float], list[float], list[dict], str]:
    """Run a lockstep plant for len(schedule) samples, answering sample k with schedule[k]
    (a float, or SKIP; the plant waits ``lockstep.step_timeout`` for it). Returns the applied flows and true levels per sample, the plant's
    statuses and its log."""
    n = len(schedule)
    step_timeout = SKIP_TIMEOUT if any(c is SKIP for c in schedule) else ANSWER_TIMEOUT
    plant = start_node("plant", env, logdir, {"clock_mode": "lockstep", "lockstep.step_timeout": step_timeout,
                                              "lockstep.autostart": False, "stop_time": n * T_S, "command_sources": "any",
                                              **params})
    probe = Probe(env)
    try:
        pub = probe.publisher("/tank/inlet_flow", Float64)
        probe.subscribe("/tank/applied_inlet_flow", Float64)
        probe.subscribe("/tank/true_level", Float64)
        probe.subscribe("/diagnostics", DiagnosticArray)
        state = {"k": 0}

        def on_level(_msg):
            k = state["k"]
            state["k"] += 1
            if k < n and schedule[k] is not SKIP:
                pub.publish(Float64(data=schedule[k]))

        probe.subscribe("/tank/level", Float64, callback=on_level)
        wait_for(lambda: all(sub.get_publisher_count() > 0 for sub in probe.subscriptions.values())
                 and pub.get_subscription_count() > 0, 60, "the plant to connect")
        wait_for(lambda: probe.call(Trigger, "/tank/plant/start", Trigger.Request(), timeout=30).success, 30,
                 "the plant to accept ~/start (it refuses until it sees its controller and estimator)", poll=0.1)
        code = plant.wait(60 + n * step_timeout)
        assert code == 0, plant.output()[-2000:]
        wait_for(lambda: probe.count("/tank/applied_inlet_flow") >= n, 5, "every sample")
        flows = [m.data for m in probe.messages("/tank/applied_inlet_flow")]
        levels = [m.data for m in probe.messages("/tank/true_level")]
        return flows, levels, probe.statuses("/tank/plant"), plant.output()
    finally:
        probe.close()
        stop_all([plant])


def check_physical(flows, levels):
    assert all(math.isfinite(q) and Q_MIN <= q <= Q_MAX for q in flows), flows
    assert all(math.isfinite(h) and 0.0 <= h <= H_MAX for h in levels), levels


def test_non_finite_commands_ignored(ros_env, tmp_path):
    schedule = [0.06] * 5 + [math.nan, 0.07, math.inf, 0.05, -math.inf] + [0.05] * 3
    flows, levels, statuses, log = run_plant(ros_env, tmp_path, schedule, command_timeout=20.0)
    check_physical(flows, levels)
    # applied_inlet_flow[k+1] is the flow applied over [t_k, t_k+1], i.e. the command of sample k
    assert flows[6] == 0.06 and flows[7] == 0.07 and flows[8] == 0.07 and flows[9] == 0.05 and flows[10] == 0.05
    last = statuses[-1]
    assert last["commands_ignored"] == "3" and last["failsafe_active"] == "False", last
    assert "ignored non-finite inlet flow command" in log


def test_out_of_range_commands_clamped(ros_env, tmp_path):
    above, below = Q_MAX + 0.4, Q_MIN - 0.2
    schedule = [0.06] * 3 + [above, below, 1e308, -1e308, 0.05, 0.05]
    flows, levels, statuses, log = run_plant(ros_env, tmp_path, schedule)
    check_physical(flows, levels)
    assert flows[4:9] == [Q_MAX, Q_MIN, Q_MAX, Q_MIN, 0.05], flows
    last = statuses[-1]
    assert last["commands_clamped"] == "4", last
    assert any(s["level"] == WARN and f"clipped inlet flow command {above!r}" in s["message"] for s in statuses), \
        statuses
    assert "clipped inlet flow command" in log


@pytest.mark.parametrize("missing", ["no_command", "nan_commands"])
def test_no_valid_command_for_command_timeout_drives_the_failsafe_flow(ros_env, tmp_path, missing):
    """command_timeout 3 samples and failsafe_flow 0.02 m^3/s; the last valid command is at
    sample 4 (t_4): from t_7 the valve is at 0.02 m^3/s; valid commands from sample 12 on
    release it."""
    gap = SKIP if missing == "no_command" else math.nan
    schedule = [0.06] * 5 + [gap] * 7 + [0.05] * 3
    flows, levels, statuses, _ = run_plant(ros_env, tmp_path, schedule, command_timeout=3 * T_S, failsafe_flow=0.02)
    check_physical(flows, levels)
    assert flows[5:8] == [0.06] * 3, flows  # held for command_timeout ...
    assert flows[8:13] == [0.02] * 5, flows  # ... then the fail-safe flow
    assert flows[13:] == [0.05] * 2, flows  # released by the next valid command
    active = [s for s in statuses if s["failsafe_active"] == "True"]
    assert active and all(s["level"] == WARN and s["message"] == "fail-safe flow: no command" for s in active), active
    assert statuses[-1]["failsafe_active"] == "False", statuses[-1]
