"""The controller's lifecycle through the services ``ros2 lifecycle set`` calls
(lifecycle_msgs/srv/ChangeState, GetState, GetAvailableTransitions), against a real-time plant
and estimator: no inlet_flow unless active, the first command after each activate within the
rate limit of the applied flow, what the valve does after deactivate (it holds the last command
for the plant's command_timeout, then the fail-safe flow), invalid transitions refused with the
state unchanged, and the read-only ``autostart``. One controller process for all of it."""
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, Transition
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from support.lifecycle import Lifecycle
from support.limits import DQ_MAX, TOL
from support.probe import Probe
from support.processes import start_node, wait_for
from tank_plant.ros.names import LATCHED_QOS

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

T_S = 0.25  # [s] a short sample time: the test's phases take a few seconds each
COMMAND_TIMEOUT = 1.5  # [s] the plant's: 6 samples
SETPOINT = 1.0  # [m] from h(0) = 0.4 m: the flow ramps up by DQ_MAX a sample to q_max
FLOWS_ACTIVE = 10  # flows of each active phase: the ramp is more than DQ_MAX away from the fail-safe 0


def _runs(values: list[float]) -> list[tuple[float, int]]:
    """``values`` as (value, how many times in a row)."""
    out: list[tuple[float, int]] = []
    for v in values:
        if out and out[-1][0] == v:
            out[-1] = (v, out[-1][1] + 1)
        else:
            out.append((v, 1))
    return out


def test_controller_lifecycle_every_transition_bumpless_and_the_valve_after_deactivate(
        tmp_path, ros_env, stop_at_teardown):
    common = {"sample_time": T_S}
    plant = start_node("plant", ros_env, tmp_path, {**common, "command_timeout": COMMAND_TIMEOUT,
                                                    "failsafe_flow": 0.0})
    stop_at_teardown.append(plant)
    stop_at_teardown.append(start_node("estimator", ros_env, tmp_path, common))
    controller = start_node("controller", ros_env, tmp_path, {**common, "autostart": False})
    stop_at_teardown.append(controller)
    probe = Probe(ros_env)
    try:
        probe.subscribe("/tank/inlet_flow", Float64)
        probe.subscribe("/tank/applied_inlet_flow", Float64)
        probe.subscribe("/tank/state_estimate", JointState)
        probe.subscribe("/diagnostics", DiagnosticArray)
        probe.publisher("/tank/setpoint", Float64, LATCHED_QOS).publish(Float64(data=SETPOINT))
        life = Lifecycle(probe, "/tank/controller")

        def flows(since: float = 0.0) -> list[float]:
            return [m.data for m in probe.messages("/tank/inlet_flow", since)]

        def estimates_after(t: float, n: int) -> None:
            wait_for(lambda: len(probe.messages("/tank/state_estimate", t)) >= n, 20, f"{n} estimates")

        def first_flow_bumpless(since: float) -> tuple[float, float]:
            """The first flow received after ``since`` and the applied flow received last before it."""
            wait_for(lambda: len(flows(since)) >= FLOWS_ACTIVE, 20, f"{FLOWS_ACTIVE} flows once active")
            first = probe.received("/tank/inlet_flow", since)[0]
            applied = [r.msg.data for r in probe.received("/tank/applied_inlet_flow", since) if r.wall < first.wall]
            return first.msg.data, applied[-1]

        # unconfigured: no solvers, no commands; whatever is asked that does not start here is refused
        assert life.state() == State.PRIMARY_STATE_UNCONFIGURED
        for invalid in (Transition.TRANSITION_ACTIVATE, Transition.TRANSITION_DEACTIVATE,
                        Transition.TRANSITION_CLEANUP, Transition.TRANSITION_ACTIVE_SHUTDOWN, 99):
            assert life.change(invalid) is False and life.state() == State.PRIMARY_STATE_UNCONFIGURED
        assert set(life.available()) == {"configure", "shutdown"}
        t_unconfigured = time.monotonic()
        wait_for(lambda: any(s.get("lifecycle_state") == "unconfigured"
                             for s in probe.statuses("/tank/controller", t_unconfigured)), 10,
                 "a status of the unconfigured controller")
        # the autostart parameter is read-only
        (result,) = probe.set_parameters("/tank/controller", {"autostart": True})
        assert not result.successful and "read-only" in result.reason, result.reason

        # configure: the solvers built, still no command
        assert life.set("configure") and life.state() == State.PRIMARY_STATE_INACTIVE
        t_configured = time.monotonic()
        assert life.change(Transition.TRANSITION_CONFIGURE) is False and life.state() == State.PRIMARY_STATE_INACTIVE
        estimates_after(t_configured, 8)
        assert flows() == []
        wait_for(lambda: any(s.get("lifecycle_state") == "inactive" and s["message"].startswith("lifecycle state")
                             for s in probe.statuses("/tank/controller", t_configured)), 10,
                 "a status of the inactive controller")
        # the valve: no command yet, so the plant went to its fail-safe flow after command_timeout
        wait_for(lambda: probe.messages("/tank/applied_inlet_flow")[-1].data == 0.0, 2 * COMMAND_TIMEOUT,
                 "the plant's fail-safe flow")

        # activate: commanding, the first command within the rate limit of the applied flow (0)
        t_active = time.monotonic()
        assert life.set("activate") and life.state() == State.PRIMARY_STATE_ACTIVE
        assert life.change(Transition.TRANSITION_ACTIVATE) is False and life.state() == State.PRIMARY_STATE_ACTIVE
        u0, applied0 = first_flow_bumpless(t_active)
        print(f"first activate: applied {applied0}, first flow {u0}")
        assert applied0 == 0.0 and abs(u0 - applied0) <= DQ_MAX + TOL
        ramp = flows(t_active)
        assert all(abs(b - a) <= DQ_MAX + TOL for a, b in zip(ramp, ramp[1:])), ramp
        assert ramp[-1] > 2 * DQ_MAX  # far enough from the fail-safe flow to tell a bump

        # deactivate: no command any more; the valve holds the last one for command_timeout, then 0
        assert life.set("deactivate")
        t_inactive = time.monotonic()
        assert life.state() == State.PRIMARY_STATE_INACTIVE
        u_last = flows()[-1]
        wait_for(lambda: any(s.get("failsafe_active") == "True" for s in probe.statuses("/tank/plant", t_inactive)),
                 COMMAND_TIMEOUT + 5.0, "the plant's fail-safe after deactivate")
        estimates_after(time.monotonic(), 4)
        late = [r for r in probe.received("/tank/inlet_flow", t_inactive) if r.wall > t_inactive + T_S / 2]
        assert late == [], [r.msg.data for r in late]
        applied = _runs([m.data for m in probe.messages("/tank/applied_inlet_flow", t_inactive)])
        print(f"applied flows after deactivate (value, samples): {applied}; the last command {u_last}")
        held = [n for v, n in applied if v == u_last]
        assert len(held) == 1 and COMMAND_TIMEOUT / T_S - 2 <= held[0] <= COMMAND_TIMEOUT / T_S, applied
        after = applied[[v for v, _ in applied].index(u_last) + 1:]
        assert len(after) in (1, 2) and after[-1][0] == 0.0 and after[-1][1] >= 4, applied  # [a mix,] the fail-safe
        assert all(0.0 < v < u_last for v, _ in after[:-1]), applied
        assert life.change(Transition.TRANSITION_DEACTIVATE) is False and life.state() == State.PRIMARY_STATE_INACTIVE

        # activate again: from the applied fail-safe flow, not from the last command before
        t_again = time.monotonic()
        assert life.set("activate") and life.state() == State.PRIMARY_STATE_ACTIVE
        u1, applied1 = first_flow_bumpless(t_again)
        print(f"second activate: applied {applied1}, first flow {u1} (the last command before: {u_last})")
        assert applied1 == 0.0 and abs(u1 - applied1) <= DQ_MAX + TOL

        # deactivate, cleanup (the solvers freed), configure again, shutdown
        assert life.set("deactivate") and life.set("cleanup") and life.state() == State.PRIMARY_STATE_UNCONFIGURED
        t_clean = time.monotonic()
        wait_for(lambda: any(s.get("lifecycle_state") == "unconfigured"
                             for s in probe.statuses("/tank/controller", t_clean)), 10,
                 "a status of the cleaned-up controller")
        assert life.set("configure") and life.state() == State.PRIMARY_STATE_INACTIVE
        assert life.change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN) is False  # that one is from unconfigured
        assert life.change(Transition.TRANSITION_INACTIVE_SHUTDOWN) and life.state() == State.PRIMARY_STATE_FINALIZED
        for invalid in (Transition.TRANSITION_CONFIGURE, Transition.TRANSITION_ACTIVATE):
            assert life.change(invalid) is False and life.state() == State.PRIMARY_STATE_FINALIZED
        t_final = time.monotonic()
        estimates_after(t_final, 4)
        assert probe.received("/tank/inlet_flow", t_final) == []
        assert controller.alive() and plant.alive()
    finally:
        probe.close()
