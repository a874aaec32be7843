"""The estimator's lifecycle through the services ``ros2 lifecycle set`` calls, against a
real-time plant: no state_estimate unless active, estimates from the first measurement after
activate, none after deactivate, invalid transitions refused with the state unchanged, and the
read-only ``autostart``. One estimator process for all of it."""
import math
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, Transition
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from support.lifecycle import Lifecycle
from support.probe import Probe
from support.processes import start_node, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

T_S = 0.2  # [s]
LEVEL = 0.7  # [m] the plant's h(0), held by its initial flow (no controller)


def test_estimator_lifecycle_every_transition(tmp_path, ros_env, stop_at_teardown):
    common = {"sample_time": T_S}
    stop_at_teardown.append(start_node("plant", ros_env, tmp_path, {**common, "initial_level": LEVEL,
                                                                   "command_timeout": 1000.0}))
    estimator = start_node("estimator", ros_env, tmp_path, {**common, "autostart": False})
    stop_at_teardown.append(estimator)
    probe = Probe(ros_env)
    try:
        probe.subscribe("/tank/state_estimate", JointState)
        probe.subscribe("/tank/level_estimate", Float64)
        probe.subscribe("/tank/level", Float64)
        probe.subscribe("/diagnostics", DiagnosticArray)
        life = Lifecycle(probe, "/tank/estimator")

        def levels_after(t: float, n: int) -> None:
            wait_for(lambda: len(probe.messages("/tank/level", t)) >= n, 20, f"{n} levels")

        def statuses(t: float, state: str) -> None:
            wait_for(lambda: any(s.get("lifecycle_state") == state for s in probe.statuses("/tank/estimator", t)),
                     10, f"a status of the {state} estimator")

        assert life.state() == State.PRIMARY_STATE_UNCONFIGURED
        for invalid in (Transition.TRANSITION_ACTIVATE, Transition.TRANSITION_DEACTIVATE,
                        Transition.TRANSITION_CLEANUP, 99):
            assert life.change(invalid) is False and life.state() == State.PRIMARY_STATE_UNCONFIGURED
        (result,) = probe.set_parameters("/tank/estimator", {"autostart": True})
        assert not result.successful and "read-only" in result.reason, result.reason
        t0 = time.monotonic()
        levels_after(t0, 4)
        statuses(t0, "unconfigured")
        assert life.set("configure") and life.state() == State.PRIMARY_STATE_INACTIVE
        t_inactive = time.monotonic()
        levels_after(t_inactive, 4)
        statuses(t_inactive, "inactive")
        assert probe.count("/tank/state_estimate") == 0 and probe.count("/tank/level_estimate") == 0

        assert life.set("activate") and life.state() == State.PRIMARY_STATE_ACTIVE
        t_active = time.monotonic()
        wait_for(lambda: len(probe.messages("/tank/state_estimate", t_active)) >= 4, 10, "4 estimates once active")
        estimate = dict(zip(*[getattr(probe.messages("/tank/state_estimate")[-1], f) for f in ("name", "position")]))
        assert estimate["nonlinear.level"] == pytest.approx(LEVEL, abs=1e-6)  # from the first measurement on
        assert math.isfinite(estimate["applied_inlet_flow"])
        assert life.change(Transition.TRANSITION_ACTIVATE) is False and life.state() == State.PRIMARY_STATE_ACTIVE

        assert life.set("deactivate") and life.state() == State.PRIMARY_STATE_INACTIVE
        t_off = time.monotonic()
        levels_after(t_off, 5)
        late = [r for r in probe.received("/tank/state_estimate", t_off) if r.wall > t_off + T_S / 2]
        assert late == [], len(late)
        assert life.set("cleanup") and life.state() == State.PRIMARY_STATE_UNCONFIGURED
        statuses(time.monotonic(), "unconfigured")
        assert life.set("shutdown") and life.state() == State.PRIMARY_STATE_FINALIZED
        assert life.change(Transition.TRANSITION_CONFIGURE) is False and life.state() == State.PRIMARY_STATE_FINALIZED
        assert estimator.alive()
    finally:
        probe.close()
