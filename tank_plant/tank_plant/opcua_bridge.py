"""ROS 2 lifecycle node ``plant`` of ``ros2 run tank_plant opcua_bridge``: the tank's PLC over OPC UA.

To the estimator and the controller it is the plant node: the same topics and QoS, at every
sample instant t_k = t_0 + k*T_s of the wall clock ``applied_inlet_flow`` then ``level``, a
status on /diagnostics with ``sim_time_s`` and ``level_m``; each command on ``inlet_flow`` is
written to the PLC's setpoint tag (with the heartbeat tag, one request). No ``true_level``: a
real tank has none. The OPC UA session runs in :class:`tank_plant.opcua_link.PlcLink`'s thread.

A sample is published only if every tag read in it is good, finite, fresh and within its
range (the tank's [0, h_max] and [q_min, q_max]); otherwise nothing is published and the
reason is counted (:func:`tank_plant.opcua_tags.check_reading`). Not connected: nothing is
published, /diagnostics says ERROR with the reason, the link retries with back-off.

Lifecycle (``rclpy.lifecycle``; ``autostart``, read-only, true by default, configures and
activates at start): ``configure`` reads the security files and starts connecting (it fails on
a bad parameter or file, not on a PLC that does not answer: the link keeps trying);
``activate`` starts sampling and writing; ``deactivate`` stops both: the PLC's own watchdog then
sets its valve to its fail-safe flow ``command_timeout`` after the last write; ``cleanup`` and
``shutdown`` close the session.
"""
from __future__ import annotations

import math
from pathlib import Path

from asyncua import ua
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from std_msgs.msg import Float64

from tank_plant.estimate import finite_float
from tank_plant.opcua_certs import read_password
from tank_plant.opcua_link import STOPPED, LinkSettings, PlcLink, SecuritySettings
from tank_plant.opcua_tags import REJECTIONS, Backoff, Reading, Scaling, check_reading
from tank_plant.params import package_config, read_parameter_files
from tank_plant.ros.diagnostics import STATUS_PERIOD, diagnostic_array, diagnostic_status
from tank_plant.ros.lifecycle import AUTOSTART, ManagedNode
from tank_plant.ros.names import DATA_QOS, DEFAULT_NAMESPACE, Topics
from tank_plant.ros.parameters import declare_parameters, declare_tank_parameters
from tank_plant.ros.runner import run_node
from tank_plant.table import Setting

TAG_ROLES = ("level", "flow_setpoint", "applied_flow", "heartbeat")
SCALED_ROLES = ("level", "flow_setpoint", "applied_flow")
#: Relative tolerance of the applied flow's range check (a PLC's float32 rounding).
FLOW_TOLERANCE = 1e-6

BRIDGE_SPECS = [
    Setting("endpoint", "the PLC's OPC UA endpoint (opc.tcp://host:port/path)", kind=str, read_only=True),
    *[Setting(f"tags.{role}", f"node id of the {role.replace('_', ' ')} tag (ns=I;s=... or nsu=URI;s=...)"
              + ("; empty: none" if role in ("applied_flow", "heartbeat") else ""), kind=str, read_only=True)
      for role in TAG_ROLES],
    *[s for role in SCALED_ROLES for s in (
        Setting(f"scaling.{role}.scale", f"{role}: engineering value = raw*scale + offset", read_only=True),
        Setting(f"scaling.{role}.offset", f"{role}: offset of the scaling", read_only=True))],
    Setting("security.policy", "security policy", kind=str, choices=("Basic256Sha256",), read_only=True),
    Setting("security.mode", "message security mode", kind=str, choices=("SignAndEncrypt", "Sign"), read_only=True),
    Setting("security.certificate", "the bridge's certificate (DER or PEM)", kind=str, read_only=True),
    Setting("security.private_key", "its private key (PEM)", kind=str, read_only=True),
    Setting("security.server_certificate", "the PLC's certificate, the only one trusted", kind=str, read_only=True),
    Setting("security.application_uri", "the bridge's application URI (its certificate's SAN)", kind=str,
            read_only=True),
    Setting("security.user", "user name", kind=str, read_only=True),
    Setting("security.password_file", "file whose first line is the password", kind=str, read_only=True),
    Setting("security.password_env", "environment variable of the password (without a password_file)", kind=str,
            read_only=True),
    Setting("request_timeout", "wall s for the PLC to answer a request", minimum=0.01, maximum=10.0, read_only=True),
    Setting("reconnect.initial_delay", "wall s before the first reconnection", minimum=0.01, maximum=60.0,
            read_only=True),
    Setting("reconnect.max_delay", "longest wall s between reconnections", minimum=0.01, maximum=600.0,
            read_only=True),
    Setting("max_age", "a reading older than this [s] is stale; 0: not checked", minimum=0.0, read_only=True),
    AUTOSTART,
]


class OpcUaBridge(ManagedNode):
    """The PLC behind the plant's topics (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("plant", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        self.params = declare_tank_parameters(self)
        defaults = read_parameter_files([package_config("tank_plant", "opcua_bridge.yaml")])
        self.values = declare_parameters(self, BRIDGE_SPECS, defaults)
        self.scaling = {role: Scaling(self.values[f"scaling.{role}.scale"], self.values[f"scaling.{role}.offset"])
                        for role in SCALED_ROLES}
        self.pub_level = self.create_publisher(Float64, Topics.LEVEL, DATA_QOS)
        self.pub_applied = self.create_publisher(Float64, Topics.APPLIED_FLOW, DATA_QOS)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, DATA_QOS)
        self.sub_command = self.create_subscription(Float64, Topics.INLET_FLOW, self._on_command, DATA_QOS)
        self.link: PlcLink | None = None
        self.active = False
        self.k = 0
        self.level: float | None = None
        self.flow_written: float | None = None
        self.heartbeat = 0
        self.counts = {"samples_published": 0, "samples_not_connected": 0, "writes": 0, "writes_refused": 0,
                       "writes_not_connected": 0, "commands_clamped": 0, "commands_ignored": 0,
                       **{f"rejected_{r}": 0 for r in REJECTIONS}}
        self._warning = ""
        self.create_timer(STATUS_PERIOD, self._on_status_timer, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.start(self.values["autostart"])
        self.get_logger().info(f"OPC UA bridge ready: {self.values['endpoint']}, T_s={self.params.T_s} s")

    # -- lifecycle ---------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        v = self.values
        try:
            security = SecuritySettings(
                policy=v["security.policy"], mode=v["security.mode"], certificate=v["security.certificate"],
                private_key=v["security.private_key"], server_certificate=v["security.server_certificate"],
                user=v["security.user"], password=read_password(v["security.password_file"], v["security.password_env"]),
                application_uri=v["security.application_uri"])
            for name in ("certificate", "private_key", "server_certificate"):
                if not Path(getattr(security, name)).is_file():
                    raise ValueError(f"security.{name}: {getattr(security, name)} is not a file")
            if not v["tags.level"] or not v["tags.flow_setpoint"]:
                raise ValueError("tags.level and tags.flow_setpoint must be given")
            if v["request_timeout"] >= self.params.T_s:
                raise ValueError(f"request_timeout must be < sample_time ({self.params.T_s} s)")
            tags = {role: v[f"tags.{role}"] for role in TAG_ROLES if v[f"tags.{role}"]}
            settings = LinkSettings(v["endpoint"], tags, security, v["request_timeout"],
                                    Backoff(v["reconnect.initial_delay"], 2.0, v["reconnect.max_delay"]))
            self.link = PlcLink(settings, self._on_link_state)
        except (OSError, ValueError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.link.start()
        self.get_logger().info(f"configured: connecting to {v['endpoint']}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        roles = ["level"] + (["applied_flow"] if "applied_flow" in self.link.settings.tags else [])
        self.active = True
        self.link.start_sampling(self.params.T_s, roles, self._on_sample)
        self.get_logger().info("active: publishing the samples, writing the commands")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.link.stop_sampling()
        self.get_logger().warning(
            "inactive: no samples, no writes; the PLC's watchdog sets its valve to the fail-safe flow "
            "command_timeout after the last write")
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self._close()
        return TransitionCallbackReturn.SUCCESS

    def _close(self) -> None:
        link, self.link = self.link, None
        if link is not None:
            link.stop()

    def destroy_node(self) -> None:
        self.active = False
        self._close()
        super().destroy_node()

    # -- the link's thread -------------------------------------------------------------
    def _on_link_state(self, connected: bool, reason: str) -> None:
        if connected or reason == STOPPED:
            self.get_logger().info(f"connected to {self.values['endpoint']}" if connected else reason)
        else:
            self.get_logger().error(reason, throttle_duration_sec=5.0)

    def _on_sample(self, k: int, readings: dict[str, Reading] | None) -> None:
        if not self.active:
            return
        self.k = k
        if readings is None:
            self.counts["samples_not_connected"] += 1
        else:
            level, why = check_reading(readings["level"], self.scaling["level"], 0.0, self.params.h_max,
                                       self.values["max_age"])
            flow, flow_why = self._applied_flow(readings)
            why = why or flow_why
            if why is not None:
                self.counts[f"rejected_{why}"] += 1
                status = readings["level"].status
                self._warning = f"sample {k} not published: {why} (level status {status})"
                self.get_logger().warning(self._warning, throttle_duration_sec=5.0)
            else:
                self.pub_applied.publish(Float64(data=flow))
                self.pub_level.publish(Float64(data=level))
                self.level = level
                self.counts["samples_published"] += 1
        self._publish_diagnostics()

    def _applied_flow(self, readings: dict[str, Reading]) -> tuple[float | None, str | None]:
        p = self.params
        if "applied_flow" not in readings:
            return (self.flow_written, None) if self.flow_written is not None else (None, "not_finite")
        slack = FLOW_TOLERANCE * max(abs(p.q_max), 1.0)
        return check_reading(readings["applied_flow"], self.scaling["applied_flow"], p.q_min - slack, p.q_max + slack,
                             self.values["max_age"])

    def _on_write_done(self, future) -> None:
        statuses = future.result()
        if statuses is None:
            self.counts["writes_not_connected"] += 1
            return
        refused = {role: s for role, s in statuses.items() if s != "Good"}
        if refused:
            self.counts["writes_refused"] += 1
            self._warning = "the PLC refused the write: " + ", ".join(f"{r} {s}" for r, s in refused.items())
            self.get_logger().warning(self._warning, throttle_duration_sec=5.0)

    # -- the executor's thread ---------------------------------------------------------
    def _on_command(self, msg: Float64) -> None:
        value = finite_float(msg.data)
        if not self.active or self.link is None:
            return
        if value is None:
            self.counts["commands_ignored"] += 1
            self._warning = f"ignored non-finite inlet flow command {msg.data!r}"
            return
        p = self.params
        clipped = min(max(value, p.q_min), p.q_max)
        if clipped != value:
            self.counts["commands_clamped"] += 1
            self._warning = f"clipped inlet flow command {value!r} to {clipped}"
        self.heartbeat = (self.heartbeat + 1) % 2**32
        self.flow_written = clipped
        self.counts["writes"] += 1
        self.link.write({"flow_setpoint": (self.scaling["flow_setpoint"].to_raw(clipped), ua.VariantType.Double),
                         "heartbeat": (self.heartbeat, ua.VariantType.UInt32)}).add_done_callback(self._on_write_done)

    def _on_status_timer(self) -> None:
        if not self.active:
            self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        link = self.link
        connected = link is not None and link.connected
        state = self.lifecycle_state()
        if link is None:
            level, message = DiagnosticStatus.WARN, f"lifecycle state {state}: not connected"
        elif not connected:
            level, message = DiagnosticStatus.ERROR, link.reason
        elif self._warning:
            level, message = DiagnosticStatus.WARN, self._warning
        else:
            level, message = DiagnosticStatus.OK, "ok" if self.active else f"lifecycle state {state}"
        values = {"lifecycle_state": state, "connected": connected, "endpoint": self.values["endpoint"],
                  "sim_time_s": self.k * self.params.T_s, "sample": self.k,
                  "level_m": self.level if self.level is not None else math.nan,
                  "inlet_flow_m3s": self.flow_written if self.flow_written is not None else math.nan,
                  "connection_attempts": link.attempts if link else 0, "connections": link.connections if link else 0,
                  **self.counts}
        status = diagnostic_status(self.get_fully_qualified_name(), f"conical tank (OPC UA {self.values['endpoint']})",
                                   level, message, values)
        self.pub_diagnostics.publish(diagnostic_array(self, status))
        self._warning = ""


def main(args: list[str] | None = None) -> int:
    return run_node(OpcUaBridge, args)


if __name__ == "__main__":
    raise SystemExit(main())
