"""Switching the controller NMPC -> LMPC -> NMPC while the tank runs (accelerated plant),
through the controller's parameter service as ``ros2 param set /tank/controller mode lmpc``
does: bumpless (no move beyond the rate limit), shown on /diagnostics and on the latched
``controller_mode``; an unknown mode is rejected with a reason and changes nothing."""
from __future__ import annotations

import math

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, String

from support.limits import DQ_MAX as RATE_LIMIT
from support.limits import Q_MAX, Q_MIN
from support.limits import TOL as TOLERANCE
from support.probe import Probe
from support.processes import stop_all, wait_for
from support.stacks import start_stack

pytestmark = [pytest.mark.ros, pytest.mark.realtime, pytest.mark.filterwarnings("ignore::DeprecationWarning")]

SETPOINT = 1.0  # from the steady state at h_L: a ramp up, saturation, then the flow comes down


def test_switch_nmpc_lmpc_nmpc_at_run_time(ros_env, tmp_path):
    client = Probe(ros_env)
    samples: list[dict] = []  # the controller's per-sample status values
    idle: list[dict] = []
    flows: list[float] = []
    modes: list[str] = []

    def on_diagnostics(msg):
        for status in msg.status:
            if status.name == "/tank/controller":
                values = {kv.key: kv.value for kv in status.values}
                (samples if "t_s" in values else idle).append(values)

    reliable = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node = client.node
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, reliable)
    node.create_subscription(Float64, "/tank/inlet_flow", lambda m: flows.append(m.data), reliable)
    node.create_subscription(String, "/tank/controller_mode", lambda m: modes.append(m.data), latched)

    def set_mode(value):
        (result,) = client.set_parameters("/tank/controller", {"mode": value})
        return result

    def get_mode():
        return client.get_parameters("/tank/controller", ["mode"])["mode"]

    def connected(processes):
        def ready():
            for p in processes:
                assert p.alive(), p.output()[-3000:]
            return any(v.get("estimate_connected") == "True" and v.get("reference_source") == "setpoint" for v in idle)
        wait_for(ready, 60, "the controller to have its setpoint and estimates")

    stack = []
    try:
        # the valve holds the initial flow until the first command (the accelerated plant
        # does not wait for its controller)
        stack = start_stack(ros_env, tmp_path, rate=10.0, plant={"command_timeout": 1000.0},
                            reference={"scenario.reference_times": [0.0], "scenario.reference_levels": [SETPOINT]},
                            before_plant=connected)

        def count(mode=None):
            return sum(1 for s in samples if mode is None or s["mode"] == mode)
        wait_for(lambda: count() >= 3, 60, "3 samples")
        assert get_mode() == "nmpc"
        result = set_mode("lmpc")
        assert result.successful, result.reason
        wait_for(lambda: count("lmpc") >= 8, 30, "8 LMPC samples")
        assert get_mode() == "lmpc"
        result = set_mode("nmpc")
        assert result.successful, result.reason
        switched_back = len(samples)
        wait_for(lambda: len(samples) - switched_back >= 4 and samples[-1]["mode"] == "nmpc", 30,
                          "4 NMPC samples after the switch back")
        rejected = set_mode("foo")
        before_foo = len(samples)
        assert get_mode() == "nmpc"
        wait_for(lambda: len(samples) - before_foo >= 4, 30, "4 samples after 'foo'")
        wait_for(lambda: len(flows) >= len(samples) and len(modes) >= 3, 5, "every command")
        for p in stack:
            assert p.alive(), p.output()[-3000:]
    finally:
        stop_all(stack)
        client.close()

    # the unknown mode: rejected with a reason naming the choices, nothing changed
    assert not rejected.successful
    assert "foo" in rejected.reason and "nmpc" in rejected.reason and "lmpc" in rejected.reason, rejected.reason
    assert {s["mode"] for s in samples[before_foo:]} == {"nmpc"}
    assert modes == ["nmpc", "lmpc", "nmpc"]  # latched controller_mode: one message per switch

    # the switches on /diagnostics: nmpc... lmpc... nmpc..., a mode_event on the first sample of each
    sequence = [s["mode"] for s in samples]
    runs = [m for i, m in enumerate(sequence) if i == 0 or m != sequence[i - 1]]
    assert runs == ["nmpc", "lmpc", "nmpc"], sequence
    events = [(i, s["mode_event"]) for i, s in enumerate(samples) if "mode_event" in s]
    first_lmpc = sequence.index("lmpc")
    first_nmpc_again = sequence.index("nmpc", first_lmpc)
    assert events == [(first_lmpc, "switched nmpc -> lmpc"), (first_nmpc_again, "switched lmpc -> nmpc")]
    # both controllers solved at every sample after the first (no fallback caused by a switch)
    assert all(s["status"] == "optimal" for s in samples[1:]), [s["status"] for s in samples]

    # bumpless: each command within the rate limit of the flow applied over the past sample ...
    for i, s in enumerate(samples):
        u, u_prev = float(s["inlet_flow_m3s"]), float(s["previous_input_m3s"])
        assert abs(u - u_prev) <= RATE_LIMIT + TOLERANCE, (i, s["mode"], u, u_prev)
    # ... and of the previous command, as published on inlet_flow (the same numbers)
    assert [float(s["inlet_flow_m3s"]) for s in samples] == flows[:len(samples)]
    steps = [b - a for a, b in zip(flows, flows[1:])]
    around = {i - 1 for i in (first_lmpc, first_nmpc_again)} | {first_lmpc, first_nmpc_again}
    print(f"flows: {[round(u, 5) for u in flows]}")
    print(f"steps at the switches: {[round(steps[i - 1], 6) for i in sorted(around) if i >= 1]}; "
          f"largest step {max(abs(d) for d in steps):.6f}")
    assert all(abs(steps[i - 1]) <= RATE_LIMIT + TOLERANCE for i in around if i >= 1)
    assert max(abs(d) for d in steps) <= RATE_LIMIT + TOLERANCE
    # the loop really moved the flow while switching: the ramp up and the way down
    assert max(flows) >= 0.9 * Q_MAX and any(d < -1e-4 for d in steps[first_lmpc:])
    assert all(math.isfinite(u) and Q_MIN <= u <= Q_MAX for u in flows)
