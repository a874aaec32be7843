"""ROS 2 node ``plant``: the simulated conical tank.

Publishes, at every sample t_k = k*T_s, in this order: ``applied_inlet_flow``
(the mean flow applied since the previous sample), ``level`` (measured) and
``true_level``; applies the last command received on ``inlet_flow`` from its own
namespace's controller (parameter ``command_sources``, see tank_plant.command_source).

Clock modes (parameter ``clock_mode``, read-only; their rules in :mod:`tank_plant.clock`,
which this node feeds with its timers, commands and start requests):

* ``realtime``: wall time; samples on a wall timer, each its own instant of the wall clock.
* ``accelerated``: publishes ``/clock`` in steps of ``clock_step`` at
  ``real_time_factor`` times wall speed; the other nodes run with use_sim_time.
* ``lockstep``: publishes ``/clock`` and advances sim time as fast as the other
  nodes allow, deterministically. Per sample k: publish /clock = t_k, then
  applied flow, level and true level; wait for the sample's command on
  ``inlet_flow`` (at most ``lockstep.step_timeout`` wall seconds); apply it and
  integrate to t_{k+1}. Starts when a controller and an estimator are connected
  (``lockstep.autostart``) or on the ``~/start`` service, and, with
  ``stop_time`` > 0, exits after the command of the last sample before it.
"""
from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64
from std_srvs.srv import Trigger

from tank_plant.clock import CLOCK_MODES, NS, Action, ClockServer
from tank_plant.command_source import COMMAND_SOURCES, REFRESH_INTERVAL, CommandSources, Publisher
from tank_plant.params import package_config, read_parameter_files
from tank_plant.process import PlantProcess, ValveSettings
from tank_plant.estimate import finite_float
from tank_plant.ros.diagnostics import diagnostic_array, diagnostic_status
from tank_plant.ros.graph import publishers_matched, subscribed_by
from tank_plant.ros.names import DATA_QOS, DEFAULT_NAMESPACE, Topics
from tank_plant.ros.outputs import listened
from tank_plant.ros.sender import SubscriptionWithSender
from tank_plant.ros.parameters import (
    accepted, check_choices, declare_parameters, declare_tank_parameters, rejected,
)
from tank_plant.table import Setting
from tank_plant.ros.runner import run_node
from tank_plant.simulator import DisturbanceProfile, IntegratorSettings

#: Until it starts, the plant checks this often [wall s] whether it may start (autostart).
#: Once running in lockstep, its watchdog fires only while a command is late: CLOCK_REPEAT
#: s (or lockstep.step_timeout, if shorter) after the sample began and again every as long.
WATCHDOG_PERIOD = 0.005
#: Until the first command: checked this often, logged at most once per WAITING_LOG_PERIOD [wall s].
WAITING_CHECK_PERIOD = 0.5
WAITING_LOG_PERIOD = 5.0
#: A refused command is logged at most once per this long [wall s].
REFUSAL_LOG_PERIOD = 1.0


PLANT_SPECS = [
    Setting("clock_mode", "realtime | accelerated | lockstep", read_only=True, choices=CLOCK_MODES, kind=str),
    Setting("real_time_factor", "accelerated mode: sim seconds per wall second", minimum=1e-3, maximum=1e4, read_only=True),
    Setting("clock_step", "accelerated mode: /clock step [s of sim time]", minimum=1e-3, maximum=10.0, read_only=True),
    Setting("initial_level", "level at start h(0) [m]", minimum=0.0, read_only=True),
    Setting("initial_flow", "inlet flow before the first command [m^3/s]; < 0: steady state of h(0)", read_only=True),
    Setting("disturbance", "unmeasured inlet-flow disturbance [m^3/s]", minimum=-1.0, maximum=1.0),
    Setting("disturbance_start", "sim time the disturbance starts [s]", minimum=0.0),
    Setting("disturbance_profile.times", "breakpoints [s] of a piecewise-constant inlet-flow disturbance added to "
            "the one above (strictly increasing)", kind=list, read_only=True),
    Setting("disturbance_profile.values", "its values [m^3/s], each from its breakpoint on", kind=list, read_only=True),
    Setting("noise_std", "measurement noise standard deviation [m]", minimum=0.0, maximum=1.0, read_only=True),
    Setting("seed", "seed of the measurement noise", minimum=0, read_only=True),
    Setting("command_sources", "whose inlet_flow commands are applied: controller (the publisher of this "
            "namespace's controller node) | any (every publisher: commands by hand)", read_only=True,
            choices=COMMAND_SOURCES, kind=str),
    Setting("command_timeout", "no valid command for this long [s] -> fail-safe flow", minimum=1e-3),
    Setting("failsafe_flow", "fail-safe inlet flow [m^3/s] (0 closes the inlet)", minimum=0.0),
    Setting("stop_time", "sim time [s] at which the plant stops and exits; 0 runs forever", minimum=0.0, read_only=True),
    Setting("lockstep.autostart", "lockstep and accelerated: start once a controller (one command_sources "
                  "takes) and an estimator are connected (false: wait for ~/start)", read_only=True),
    Setting("lockstep.wait_for_subscribers", "lockstep and accelerated: node names (e.g. recorder) that must "
                  "subscribe to every plant topic before it starts", read_only=True),
    Setting("lockstep.step_timeout", "lockstep: wall seconds to wait for a sample's command", minimum=1e-3, maximum=60.0),
]


class PlantNode(Node):
    """The simulated tank (see the module docstring)."""

    def __init__(self, integrator: IntegratorSettings = IntegratorSettings(), **kwargs) -> None:
        """``integrator``: how the tank is integrated (the fleet takes the closed form, ``exact``)."""
        super().__init__("plant", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        self.params = declare_tank_parameters(self)
        defaults = read_parameter_files([package_config("tank_plant", "plant.yaml")])
        values = declare_parameters(self, PLANT_SPECS, defaults)
        if values["initial_level"] > self.params.h_max:
            raise ValueError(f"parameter 'initial_level' must be <= tank.height ({self.params.h_max}), got {values['initial_level']}")
        self.mode = values["clock_mode"]
        self.clock = ClockServer(self.mode, self.params.T_s, stop_time=values["stop_time"],
                                 step_timeout=values["lockstep.step_timeout"], clock_step=values["clock_step"],
                                 autostart=values["lockstep.autostart"])
        self._disturbance = (values["disturbance"], values["disturbance_start"])
        try:
            self._disturbance_profile = DisturbanceProfile.from_lists(values["disturbance_profile.times"],
                                                                      values["disturbance_profile.values"])
        except ValueError as exc:
            raise ValueError(f"parameters 'disturbance_profile.times' and 'disturbance_profile.values': {exc}") from None
        valve = ValveSettings.from_mapping(values, source="plant parameters")
        self.process = PlantProcess(self.params, values["initial_level"], valve, disturbance=self._total_disturbance(),
                                    noise_std=values["noise_std"], seed=values["seed"], integrator=integrator)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.pub_level = self.create_publisher(Float64, Topics.LEVEL, DATA_QOS)
        self.pub_true_level = self.create_publisher(Float64, Topics.TRUE_LEVEL, DATA_QOS)
        self.pub_applied = self.create_publisher(Float64, Topics.APPLIED_FLOW, DATA_QOS)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, DATA_QOS)
        self.pub_clock = None if self.mode == "realtime" else self.create_publisher(ClockMsg, Topics.CLOCK, DATA_QOS)
        self.sub_command = SubscriptionWithSender(self, Float64, Topics.INLET_FLOW, DATA_QOS, self._on_command)
        self.sources = CommandSources(values["command_sources"], self.get_namespace(), self._command_publishers)

        self._last_warning = ""
        self._failsafe_logged = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.settle_timer = self.create_timer(REFRESH_INTERVAL, self._on_settle, clock=steady)
        self.settle_timer.cancel()
        self.waiting_timer = self.create_timer(WAITING_CHECK_PERIOD, self._on_waiting_for_command, clock=steady)
        if self.mode == "realtime":
            self.create_timer(self.params.T_s, lambda: self._do(self.clock.on_realtime_timer(time.monotonic())),
                              clock=steady)
            self._do(self.clock.begin_realtime(time.monotonic()))
            self._on_waiting_for_command()  # it runs from now on: said at once, not after the first check
        else:  # sim time: paused until started (autostart or ~/start), so no sample is lost to start-up
            self.wait_for_subscribers = [n for n in values["lockstep.wait_for_subscribers"] if n]
            self.create_service(Trigger, "~/start", self._on_start)
            if self.mode == "accelerated":
                self.create_timer(values["clock_step"] / values["real_time_factor"],
                                  lambda: self._do(self.clock.on_accelerated_timer()), clock=steady)
            self.watchdog = self.create_timer(WATCHDOG_PERIOD, self._on_watchdog, clock=steady)
        self.get_logger().info(f"plant ready: clock_mode={self.mode}, h(0)={values['initial_level']} m, "
                               f"T_s={self.params.T_s} s")

    # -- parameters ------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Parameter]):
        for p in parameters:
            reason = check_choices(PLANT_SPECS, p.name, p.value)
            if reason:
                return rejected(reason)
            if p.name == "failsafe_flow" and not self.params.q_min <= p.value <= self.params.q_max:
                return rejected(f"failsafe_flow must lie in [{self.params.q_min}, {self.params.q_max}] m^3/s")
        for p in parameters:
            if p.name in ("disturbance", "disturbance_start"):
                d, start = self._disturbance
                self._disturbance = (p.value, start) if p.name == "disturbance" else (d, p.value)
                self.process.tank.set_disturbance(self._total_disturbance())
            elif p.name in ("command_timeout", "failsafe_flow"):
                valve = self.process.valve
                self.process.valve = ValveSettings(
                    valve.initial_flow,
                    p.value if p.name == "command_timeout" else valve.command_timeout,
                    p.value if p.name == "failsafe_flow" else valve.failsafe_flow,
                )
            elif p.name == "lockstep.step_timeout":
                self.clock.step_timeout = p.value
                if self.clock.lockstep and self.clock.running:
                    self._set_watchdog_period()
        return accepted()

    def _total_disturbance(self) -> DisturbanceProfile:
        """d(t): the ``disturbance`` step at ``disturbance_start`` plus the ``disturbance_profile``."""
        d, start = self._disturbance
        return self._disturbance_profile.plus_step(d, start)

    # -- time ------------------------------------------------------------------------
    def _do(self, actions: list[Action]) -> None:
        """What the clock server says, in its order."""
        for action in actions:
            if action is Action.CLOCK:
                self.pub_clock.publish(ClockMsg(clock=self._stamp()))
            elif action is Action.SAMPLE:
                self._publish_sample()
            elif action is Action.AWAIT:
                self.watchdog.reset()
            elif action is Action.LATE:
                self.get_logger().warning(f"lockstep: no command within {self.clock.step_timeout} s at "
                                          f"t = {self.clock.previous_t} s; going on without it",
                                          throttle_duration_sec=1.0)
            elif action is Action.FINISH:
                self._finish()

    def _stamp(self):
        return Time(nanoseconds=self.clock.sim_ns).to_msg()

    # -- the sample ------------------------------------------------------------------
    def _publish_sample(self) -> None:
        sample = self.process.sample(self.clock.t)
        self._log_valve_state()
        self.pub_applied.publish(Float64(data=sample.applied_flow))
        self.pub_level.publish(Float64(data=sample.measured_level))
        if listened(self.pub_true_level):
            self.pub_true_level.publish(Float64(data=sample.true_level))
        self._publish_diagnostics()

    def _publish_diagnostics(self) -> None:
        if not listened(self.pub_diagnostics):
            self._last_warning = ""
            return
        p = self.process
        level = DiagnosticStatus.WARN if (p.failsafe_active or self._last_warning) else DiagnosticStatus.OK
        message = "fail-safe flow: no command" if p.failsafe_active else (self._last_warning or "ok")
        status = diagnostic_status(
            f"{self.get_fully_qualified_name()}", "conical tank (simulated)", level, message,
            {"clock_mode": self.mode, "sim_time_s": self.clock.t, "sample": self.clock.k, "level_m": p.tank.h,
             "inlet_flow_m3s": p.flow, "failsafe_active": p.failsafe_active,
             "commands_clamped": p.commands_clamped, "commands_ignored": p.commands_ignored,
             "commands_refused": self.sources.refused, "command_sources": self.sources.policy,
             "spilled_volume_m3": p.tank.spilled_volume},
        )
        msg = diagnostic_array(self, status)
        msg.header.stamp = self._stamp()
        self.pub_diagnostics.publish(msg)
        self._last_warning = ""

    def _command_publishers(self) -> list[Publisher]:
        return [Publisher(bytes(i.endpoint_gid), i.node_name, i.node_namespace)
                for i in self.get_publishers_info_by_topic(self.sub_command.topic_name)]

    def _on_command(self, msg: Float64, gid: bytes) -> None:
        refused = self.sources.refused
        for command in self.sources.offer(msg, gid, time.monotonic(), self.sub_command.get_publisher_count()):
            self._apply_command(command)
        self._report_refusals(refused)
        if self.sources.pending and self.settle_timer.is_canceled():
            self.settle_timer.reset()

    def _on_settle(self) -> None:
        """Commands waiting for the graph to name their publisher's node: applied or refused."""
        refused = self.sources.refused
        for command in self.sources.settle(time.monotonic(), self.sub_command.get_publisher_count()):
            self._apply_command(command)
        self._report_refusals(refused)
        if not self.sources.pending:
            self.settle_timer.cancel()

    def _report_refusals(self, before: int) -> None:
        if self.sources.refused != before:
            self._last_warning = (f"refused inlet_flow command from {self.sources.last_refused}: only "
                                  f"{self.sources.controller} commands the valve (command_sources: {self.sources.policy})")
            self.get_logger().warning(self._last_warning, throttle_duration_sec=REFUSAL_LOG_PERIOD)

    def _apply_command(self, msg: Float64) -> None:
        value = finite_float(msg.data)
        reason = self.process.command(msg.data if value is None else value, self._command_time())
        self._log_valve_state()
        if reason:
            self._last_warning = reason
            self.get_logger().warning(reason, throttle_duration_sec=1.0)
        self._do(self.clock.on_command(time.monotonic()))

    def _command_time(self) -> float:
        return max(self.clock.command_time(time.monotonic()), self.process.t)

    def _log_valve_state(self) -> None:
        """WARN when the fail-safe engages and when a command releases it."""
        p = self.process
        if p.failsafe_active == self._failsafe_logged:
            return
        self._failsafe_logged = p.failsafe_active
        if p.failsafe_active:
            self.get_logger().warning(
                f"fail-safe engaged at t = {p.t:.1f} s: no valid command on {self.sub_command.topic_name} for "
                f"{p.valve.command_timeout} s; valve set to failsafe_flow = {p.valve.failsafe_flow} m^3/s")
        else:
            self.get_logger().warning(f"fail-safe released at t = {p.t:.1f} s: valid command received, "
                                      f"valve at {p.flow} m^3/s")

    def _on_waiting_for_command(self) -> None:
        """Until the first valid command, say so (throttled): the valve holds its initial flow
        and goes to the fail-safe flow after command_timeout."""
        p = self.process
        if p.commands_applied > 0:
            self.waiting_timer.cancel()  # nothing more to say
            return
        if self.clock.running:
            self.get_logger().warning(
                f"waiting for the first command on {self.sub_command.topic_name} "
                f"({self.sub_command.get_publisher_count()} publishers): valve at {p.flow} m^3/s, "
                f"fail-safe flow {p.valve.failsafe_flow} m^3/s after {p.valve.command_timeout} s without one",
                throttle_duration_sec=WAITING_LOG_PERIOD)

    # -- start (accelerated and lockstep) ----------------------------------------------
    def _connected(self) -> bool:
        """A controller and an estimator are connected, every publisher is matched with the
        subscriptions it has discovered, and the nodes named in ``lockstep.wait_for_subscribers``
        (e.g. the recorder) subscribe to every topic the plant publishes."""
        return (self._controller_connected() and self._estimator_discovered() and publishers_matched(self)
                and subscribed_by(self, self._own_publishers(), self.wait_for_subscribers))

    def _controller_connected(self) -> bool:
        """A publisher of the command topic is matched and the graph shows the controller's
        (``command_sources`` any: any publisher), so its first command is applied."""
        matched = self.sub_command.get_publisher_count()
        if matched == 0:
            return False
        self.sources.refresh(time.monotonic(), matched)
        return self.sources.controller_known()

    def _estimator_discovered(self) -> bool:
        """A node subscribes to both the level and the applied inlet flow (an estimator needs
        the two together; one of the nodes of ``lockstep.wait_for_subscribers``, a recorder or
        a test's probe, does not count). Until both its subscriptions are discovered, the
        first sample's flow could be lost to one that is not matched yet."""
        def subscribers(publisher) -> set[tuple[str, str]]:
            return {(i.node_namespace, i.node_name) for i in self.get_subscriptions_info_by_topic(publisher.topic_name)}
        both = subscribers(self.pub_level) & subscribers(self.pub_applied)
        return any(name not in self.wait_for_subscribers for _, name in both)

    def _own_publishers(self) -> list:
        return [p for p in (self.pub_level, self.pub_true_level, self.pub_applied, self.pub_diagnostics, self.pub_clock)
                if p is not None]

    def _on_start(self, request, response):
        if not self._connected():
            response.success, response.message = False, "not connected yet (controller, estimator, subscribers)"
        else:
            response.success = self._start()
            response.message = "started" if response.success else "already running or finished"
        return response

    def _start(self) -> bool:
        if self.clock.running or self.clock.finished:
            return False
        if self.clock.lockstep:
            self._set_watchdog_period()
        else:
            self.watchdog.cancel()  # accelerated: the clock tick does the rest
        self.get_logger().info(f"{self.mode}: started")
        self._do(self.clock.start(time.monotonic()))
        return True

    def _set_watchdog_period(self) -> None:
        self.watchdog.timer_period_ns = round(self.clock.watchdog_period * NS)

    def _finish(self) -> None:
        """The stop time is reached: integrate to it, let every subscriber (the recorder) get
        the last samples, and end the process's spin loop (exit status 0)."""
        self.process.advance_to(self.clock.t)
        self.get_logger().info(f"stop_time reached at t = {self.clock.t} s after {self.clock.k} samples")
        for publisher in self._own_publishers():
            publisher.wait_for_all_acked(Duration(seconds=2.0))
        self.context.try_shutdown()

    def _on_watchdog(self) -> None:
        if self.clock.may_start():
            if self._connected():
                self._start()
            return
        self._do(self.clock.on_watchdog(time.monotonic()))


    def destroy_node(self) -> None:
        self.sub_command.destroy()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    return run_node(PlantNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
