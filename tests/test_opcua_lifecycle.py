"""The OPC UA bridge's lifecycle through the services ``ros2 lifecycle set`` calls
(lifecycle_msgs/srv/ChangeState, GetState), against the real stand-in: what each state
publishes and writes, what the PLC's valve does once the bridge is inactive, and invalid
transitions refused with the state unchanged."""
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import State, Transition
from std_msgs.msg import Float64

from support.lifecycle import Lifecycle
from support.opcua import OpcUaRig
from support.probe import Probe
from support.processes import wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

COMMAND_TIMEOUT = 1.5


def test_bridge_lifecycle_transitions_and_invalid_ones(tmp_path, ros_env, stop_at_teardown):
    rig = OpcUaRig(tmp_path, ros_env)
    stop_at_teardown.append(rig.start_server(plant={"command_timeout": COMMAND_TIMEOUT, "failsafe_flow": 0.0}))
    bridge = rig.start_bridge(sample_time=0.5, request_timeout=0.3, autostart=False)
    stop_at_teardown.append(bridge)
    probe = Probe(ros_env)
    try:
        probe.subscribe("/tank/level", Float64)
        probe.subscribe("/diagnostics", DiagnosticArray)
        command = probe.publisher("/tank/inlet_flow", Float64)

        life = Lifecycle(probe, "/tank/plant")
        state, change = life.state, life.change

        assert state() == State.PRIMARY_STATE_UNCONFIGURED
        for invalid in (Transition.TRANSITION_ACTIVATE, Transition.TRANSITION_DEACTIVATE, Transition.TRANSITION_CLEANUP,
                        99):  # rclpy's own service would raise on these, and the node die
            assert change(invalid) is False and state() == State.PRIMARY_STATE_UNCONFIGURED
        assert probe.count("/tank/level") == 0

        # configure: connected, but neither sampling nor writing
        assert change(Transition.TRANSITION_CONFIGURE) and state() == State.PRIMARY_STATE_INACTIVE
        wait_for(lambda: any(s["connected"] == "True" for s in probe.statuses("/tank/plant")), 20, "connected")
        assert change(Transition.TRANSITION_CONFIGURE) is False and state() == State.PRIMARY_STATE_INACTIVE
        wait_for(lambda: command.get_subscription_count() >= 1, 10, "the bridge to subscribe")
        flow_before = rig.read("applied_flow")
        command.publish(Float64(data=0.07))
        t_inactive = time.monotonic()
        wait_for(lambda: len(probe.statuses("/tank/plant", t_inactive)) >= 2, 10, "two statuses while inactive")
        assert probe.count("/tank/level") == 0 and rig.read("applied_flow") == pytest.approx(flow_before)

        # activate: samples and writes
        assert change(Transition.TRANSITION_ACTIVATE) and state() == State.PRIMARY_STATE_ACTIVE
        wait_for(lambda: probe.count("/tank/level") >= 2, 10, "levels once active")
        wait_for(lambda: (command.publish(Float64(data=0.07)) or True) and rig.read("applied_flow") == pytest.approx(0.07),
                 10, "the flow written once active", poll=0.2)
        assert not rig.read("failsafe")

        # deactivate: no samples, no writes; the PLC's watchdog closes the valve after command_timeout
        assert change(Transition.TRANSITION_DEACTIVATE)
        t_deactivated = time.monotonic()
        assert state() == State.PRIMARY_STATE_INACTIVE
        levels = probe.count("/tank/level")
        command.publish(Float64(data=0.09))
        wait_for(lambda: rig.read("failsafe"), COMMAND_TIMEOUT + 3.0, "the PLC's fail-safe", poll=0.05)
        assert time.monotonic() - t_deactivated >= COMMAND_TIMEOUT - 0.5
        assert rig.read("applied_flow") == 0.0  # the fail-safe flow, not the 0.09 sent while inactive
        assert probe.count("/tank/level") == levels
        assert change(Transition.TRANSITION_DEACTIVATE) is False and state() == State.PRIMARY_STATE_INACTIVE

        # cleanup: the session closed; configure again works; shutdown finalizes
        assert change(Transition.TRANSITION_CLEANUP) and state() == State.PRIMARY_STATE_UNCONFIGURED
        t_clean = time.monotonic()
        wait_for(lambda: any("unconfigured" in s["message"] for s in probe.statuses("/tank/plant", t_clean)), 5,
                 "a status of the unconfigured bridge")
        assert change(Transition.TRANSITION_CONFIGURE) and state() == State.PRIMARY_STATE_INACTIVE
        assert change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN) is False  # that one is from unconfigured
        assert change(Transition.TRANSITION_INACTIVE_SHUTDOWN) and state() == State.PRIMARY_STATE_FINALIZED
        assert change(Transition.TRANSITION_CONFIGURE) is False and state() == State.PRIMARY_STATE_FINALIZED
        assert rig.read("level") > 0.0  # the stand-in serves on: the bridge let its session go cleanly
        assert bridge.alive()
    finally:
        probe.close()
