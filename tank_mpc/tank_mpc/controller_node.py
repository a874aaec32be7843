"""ROS 2 lifecycle node ``controller``: NMPC or LMPC on a timer of ``sample_time``.

Each sample it takes the latest ``state_estimate`` (the filter of its design
model, and the flow applied over the past sample as u_{-1}), the reference
preview r(t + k*T_s) from ``reference_trajectory`` (trajectory_msgs/JointTrajectory,
positions[0] = level [m], absolute time = header.stamp + time_from_start, a zero
stamp meaning "from receipt"; the level holds between points) or a constant
``setpoint`` (std_msgs/Float64), whichever came last; solves; publishes
``inlet_flow`` [m^3/s], ``predicted_level`` and a status on ``/diagnostics``.

Timing of the samples. On wall time (``use_sim_time`` false at start-up, the plant
in real time) each estimate is solved the moment it arrives, once per sample: sample
n is due at its own instant phase + n*T_s, where the phase is re-set by every estimate
(the estimate of sample n = round((now - phase)/T_s)), so neither a late estimate nor a
late timer shifts the later samples; a sample whose estimate has not come within
``estimate_wait`` of its instant is solved with the last one. On sim time the sample
timer starts with the first estimate, a quarter of a sample ahead of the measurements:
each sample falls due just before its estimate and is solved as soon as the estimate
arrives (at most ``estimate_wait`` wall seconds later, else with the last one).
``mode`` (nmpc | lmpc | ltv | manual) switches at run time,
bumplessly: the new controller starts from the applied input under the same rate
limit. In ``manual`` the input moves, rate-limited, to the parameter ``manual_flow`` [m^3/s]
(the operator's valve; a value outside the valve's bounds is rejected); entering manual
without setting ``manual_flow`` in the same request sets it to the applied flow (the input
holds). ``operator.*``: scheduled mode changes and manual flows (a scenario's), applied at
their samples (the parameters ``mode`` and ``manual_flow`` follow them). Fallbacks, reported on /diagnostics: a failed solve applies the shifted
previous plan (its remaining N - 1 moves), then the other controller, then holds the
input. A stale estimate (older than ``estimate_timeout``) or none moves the
input, rate-limited, to the open-loop flow that holds the reference
(k_v*sqrt(r) - d), and reports ERROR.

Lifecycle (``rclpy.lifecycle``, :class:`tank_plant.ros.lifecycle.ManagedNode`; ``autostart``,
read-only, true by default, configures and activates at start): ``configure`` builds the
solvers of every mode and waits until they run compiled (at once from the cache); ``activate``
starts commanding, bumplessly from the applied flow the next estimate reports
(:meth:`ControllerSupervisor.resume`); ``deactivate`` stops solving and publishing
``inlet_flow`` and ``predicted_level`` (lifecycle publishers): the plant's valve holds the last
command until its ``command_timeout``, then goes to its ``failsafe_flow``; ``cleanup`` frees the
solvers; ``shutdown`` finalizes. Parameters, references and estimates are taken in every state
(the latest of each is used once active); /diagnostics says the state (``lifecycle_state``).
"""
from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration as RclpyDuration
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.time import Time
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tank_mpc.controllers import wait_compiled
from tank_mpc.nmpc import SOLVERS, SQP_MAX_HORIZON
from tank_mpc.operator import operator_schedule
from tank_mpc.reference import MAX_TRAJECTORY_BYTES, MAX_TRAJECTORY_POINTS, ReferenceProfile, trajectory_profile
from tank_mpc.schedule import WallSampleSchedule
from tank_mpc.settings import MPCSettings
from tank_mpc.supervisor import ERROR, OK, WARN, ControllerSupervisor, Decision
from tank_plant.estimate import StateEstimate, finite_float
from tank_plant.modes import CONTROLLER_MODES, MANUAL
from tank_plant.params import package_config, read_parameter_files
from tank_plant.ros.diagnostics import STARTUP_STATUS_PERIOD, STATUS_PERIOD, diagnostic_array, diagnostic_status
from tank_plant.ros.delivery import WithMessageInfo
from tank_plant.ros.lifecycle import AUTOSTART, ManagedNode
from tank_plant.ros.graph import FirstDelivery, publishers_matched, subscribed_by
from tank_plant.ros.outputs import listened
from tank_plant.ros.names import (
    CLOCK_SUBSCRIPTION_QOS, COMMAND_QOS, DATA_QOS, DEFAULT_NAMESPACE, LATCHED_QOS, Topics,
)
from tank_plant.ros.parameters import (
    accepted, check_choices, declare_parameters, declare_tank_parameters, rejected,
)
from tank_plant.table import Setting
from tank_plant.ros.runner import run_node

WATCHDOG_PERIOD = 0.005
#: The sample timer fires this fraction of T_s before the estimate of the sample is due (sim time).
SAMPLE_LEAD = 0.25
#: Shortest delay a one-shot timer is armed with [s] (a period of 0 would fire continuously).
MIN_TIMER_DELAY = 1e-3
#: Reference statuses on /diagnostics: at most one per this many wall seconds [s].
REFERENCE_STATUS_PERIOD = 0.05
#: Severity of a decision -> diagnostic level.
LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR}

CONTROLLER_SPECS = [
    Setting("mode", "controller: " + " | ".join(CONTROLLER_MODES) + " (switchable at run time)",
            choices=CONTROLLER_MODES, kind=str),
    Setting("manual_flow", "the operator's flow in manual, within the valve's bounds", "m^3/s"),
    Setting("operator.times", "scheduled operator actions: their times", "s", read_only=True, kind=list),
    Setting("operator.modes", "scheduled operator actions: the mode of each ('' no action)", read_only=True,
            kind=list),
    Setting("operator.manual_flows", "scheduled operator actions: the manual flow of each", "m^3/s",
            read_only=True, kind=list),
    Setting("nmpc.solver", f"NMPC solver: sqp (compiled SQP, mpc.horizon <= {SQP_MAX_HORIZON}; longer horizons "
            "are served by fatrop) | fatrop (structure-exploiting interior point, long horizons) | ipopt",
            read_only=True, choices=SOLVERS, kind=str),
    Setting("estimate_timeout", "an estimate older than this is stale", "s", minimum=1e-3),
    Setting("estimate_wait", "wall seconds a sample waits for its estimate", "s", minimum=0.0, maximum=60.0),
    Setting("wait_for_subscribers", "node names (e.g. recorder) that must subscribe to every topic the controller "
            "publishes before its status says outputs_connected", read_only=True),
    *MPCSettings.table().values(),
    AUTOSTART,
]


class ControllerNode(ManagedNode):
    """NMPC / LMPC (see the module docstring); the policy is :class:`ControllerSupervisor`."""

    def __init__(self, **kwargs) -> None:
        super().__init__("controller", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        self.tank = declare_tank_parameters(self)
        defaults = read_parameter_files([package_config("tank_mpc", "controller.yaml")])
        self.parameter_values = declare_parameters(self, CONTROLLER_SPECS, defaults)
        values = self.parameter_values
        # Bad parameters fail the start-up, configured or not; configure builds from them.
        MPCSettings.from_mapping(values, source="controller parameters").check_against(self.tank)
        actions = [a for a in zip(values["operator.times"], values["operator.modes"], values["operator.manual_flows"])
                   if a[1] != ""]
        self.schedule_actions = operator_schedule(*map(list, zip(*actions))) if actions else ()
        self.supervisor: ControllerSupervisor | None = None  # built by configure, freed by cleanup
        self.active = False
        self.sampled = False  # a sample was solved since the last activate
        self.reference: ReferenceProfile | None = None  # the latest reference, for a supervisor built later
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # inlet_flow and predicted_level go out only while active.
        self.pub_flow = self.create_lifecycle_publisher(Float64, Topics.INLET_FLOW, DATA_QOS)
        self.pub_prediction = self.create_lifecycle_publisher(JointTrajectory, Topics.PREDICTED_LEVEL, DATA_QOS)
        # One predicted_level message, refilled each sample (its points rebuilt only when the
        # horizon changes): building N + 1 points anew took about 0.13 ms a sample at N = 10.
        self.prediction = JointTrajectory(joint_names=["level"])
        self.pub_mode = self.create_publisher(String, Topics.CONTROLLER_MODE, LATCHED_QOS)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, DATA_QOS)
        self.sub_estimate = self.create_subscription(JointState, Topics.STATE_ESTIMATE, self._on_estimate, DATA_QOS)
        # Each reference topic twice: latched, so a controller that starts late still gets the
        # current reference, and volatile, so that `ros2 topic pub` with its default QoS is heard
        # too. A latched publisher reaches both; FirstDelivery takes its message once.
        self.reference_once = FirstDelivery()
        # The trajectory arrives serialized: one too large to use is refused before it costs
        # the time to deserialize it (a 100 000-point message takes seconds).
        for qos in (LATCHED_QOS, COMMAND_QOS):
            self.create_subscription(Float64, Topics.SETPOINT, self._once(self._on_setpoint), qos)
            self.create_subscription(JointTrajectory, Topics.REFERENCE_TRAJECTORY, self._once(self._on_trajectory_raw),
                                     qos, raw=True)
        self.clock_subscription = self.create_subscription(ClockMsg, Topics.CLOCK, self._on_clock,
                                                           CLOCK_SUBSCRIPTION_QOS)

        self.estimate: StateEstimate | None = None
        self.estimate_time: Time | None = None  # node-clock time the estimate arrived
        self.estimate_measured: float | None = None  # [s] its header.stamp: when its measurement was made
        self.fresh_estimate = False  # an estimate arrived since the last sample was solved
        self.due_since: float | None = None  # wall time the estimate of the due sample is expected
        self.sample_timer = None
        self.first_clock: Time | None = None  # the first /clock message (sim time)
        self.reference_source = "none"
        self.references_received = self.references_rejected = 0
        self._pending_reference_status: tuple | None = None
        self._reference_status_sent = -math.inf
        self._mode_event = ""
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        # Wall time or sim time, fixed at start-up (see the module docstring).
        self.wall_clock = not self.get_clock().ros_time_is_active
        self.schedule = WallSampleSchedule(self.tank.T_s, values["estimate_wait"])  # on wall time
        if self.wall_clock:
            self.deadline_timer = self.create_timer(self.tank.T_s, self._on_wall_deadline, clock=steady,
                                                    autostart=False)
        else:  # runs only while something is awaited (see _on_watchdog)
            self.watchdog = self.create_timer(WATCHDOG_PERIOD, self._on_watchdog, clock=steady, autostart=False)
        # Timers that have work only now and then run only then (the flush of a throttled
        # reference status; the idle status until the first sample): a fleet of controllers
        # in one process does not wake up for nothing.
        self.reference_status_timer = self.create_timer(REFERENCE_STATUS_PERIOD, self._flush_reference_status,
                                                        clock=steady, autostart=False)
        self.idle_timer = self.create_timer(STATUS_PERIOD, self._on_idle_status, clock=steady)
        self.pub_mode.publish(String(data=values["mode"]))
        self.start(values["autostart"])
        self.get_logger().info(f"controller ready ({self.lifecycle_state()}): mode={values['mode']}, "
                               f"N={values['mpc.horizon']}, T_s={self.tank.T_s} s")

    # -- lifecycle ---------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        values = self.parameter_values
        started = time.monotonic()
        try:
            supervisor = ControllerSupervisor(
                self.tank, MPCSettings.from_mapping(values, source="controller parameters"), values["mode"],
                values["nmpc.solver"], values["estimate_timeout"], self.schedule_actions)
            if values["mode"] == MANUAL:
                supervisor.set_manual_flow(values["manual_flow"])
        except (ValueError, RuntimeError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        # The first sample solves with the compiled solvers (at once from the cache that
        # `make setup` fills; else after compiling them, a few seconds once per machine).
        in_process = wait_compiled(supervisor.controllers)
        if self.reference is not None:
            supervisor.set_reference(self.reference)
        self.supervisor = supervisor
        self.get_logger().info(f"configured: solvers loaded in {time.monotonic() - started:.2f} s"
                               + (f"; in-process: {', '.join(in_process)}" if in_process else ""))
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.supervisor.resume()
        self.schedule = WallSampleSchedule(self.tank.T_s, self.parameter_values["estimate_wait"])
        self.fresh_estimate, self.due_since, self.sampled = False, None, False
        self.active = True
        self._idle_status_every(STARTUP_STATUS_PERIOD)  # "waiting for the first state estimate" until a sample
        self.get_logger().info("active: commanding from the next estimate, from its applied flow")
        return super().on_activate(state)  # the lifecycle publishers

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_sampling()
        self.get_logger().warning("inactive: no inlet_flow; the plant's valve holds the last command until its "
                                  "command_timeout, then goes to its failsafe_flow")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.supervisor = None
        self.get_logger().info("cleaned up: solvers freed")
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_sampling()
        self.supervisor = None
        return super().on_deactivate(state)  # the lifecycle publishers off (from active)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self.on_shutdown(state)

    def _stop_sampling(self) -> None:
        """No sample is solved from now on (timers stopped; the next activate starts afresh)."""
        self.active = self.sampled = False
        if self.wall_clock:
            self.deadline_timer.cancel()
        else:
            self.watchdog.cancel()
            if self.sample_timer is not None:
                self.destroy_timer(self.sample_timer)
                self.sample_timer = None
        self.due_since = None
        self._idle_status_every(STATUS_PERIOD)  # the state goes on /diagnostics

    def _idle_status_every(self, period: float) -> None:
        self.idle_timer.timer_period_ns = round(period * 1e9)
        self.idle_timer.reset()

    # -- parameters --------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Parameter]):
        values = dict(self.parameter_values)
        for p in parameters:
            reason = check_choices(CONTROLLER_SPECS, p.name, p.value)
            if reason:
                return rejected(reason)
            values[p.name] = p.value
        names = {p.name for p in parameters}
        q_min, q_max = self.tank.q_min, self.tank.q_max
        manual_flow = finite_float(values["manual_flow"])
        if "manual_flow" in names and (manual_flow is None or not q_min <= manual_flow <= q_max):
            return rejected(f"manual_flow must be a finite number in [{q_min}, {q_max}] m^3/s, "
                            f"got {values['manual_flow']!r}")
        sup = self.supervisor
        try:
            settings = MPCSettings.from_mapping(values, source="controller parameters")
            if sup is None:  # unconfigured: checked now, built by configure
                settings.check_against(self.tank)
            else:
                sup.configure(settings)
        except (ValueError, RuntimeError) as exc:
            return rejected(str(exc))
        mode_changed = values["mode"] != self.parameter_values["mode"]
        self.parameter_values = values
        self.schedule.estimate_wait = values["estimate_wait"]
        if sup is None:  # the mode configure starts in; the estimator follows it at once
            if mode_changed:
                self.pub_mode.publish(String(data=values["mode"]))
            return accepted()
        sup.estimate_timeout = values["estimate_timeout"]
        self._mode_changed(sup.switch(values["mode"]), sup.mode)
        if "manual_flow" in names:
            sup.set_manual_flow(manual_flow)
        return accepted()

    def _mode_changed(self, event: str, mode: str) -> None:
        """After a switch to ``mode`` (``event`` its text, '' none): on /diagnostics at the next
        sample and on controller_mode."""
        if event:
            self._mode_event = event
            self.pub_mode.publish(String(data=mode))
            self.get_logger().info(event)

    def _follow_operator(self) -> None:
        """The parameters ``mode`` and ``manual_flow`` as the supervisor has them after a sample
        (a scheduled action, or the applied flow taken on entering manual)."""
        sup, values = self.supervisor, self.parameter_values
        changes = []
        if sup.mode != values["mode"]:
            changes.append(Parameter("mode", value=sup.mode))
        if sup.manual_flow is not None and sup.manual_flow != values["manual_flow"]:
            changes.append(Parameter("manual_flow", value=sup.manual_flow))
        if changes:
            self.set_parameters_atomically(changes)

    # -- inputs ------------------------------------------------------------------------
    def _on_estimate(self, msg: JointState) -> None:
        try:
            self.estimate = StateEstimate.from_fields(zip(msg.name, msg.position))
        except ValueError as exc:
            self.get_logger().warning(f"ignored {exc}", throttle_duration_sec=1.0)
            return
        self.estimate_time = self.get_clock().now()
        stamp = Time.from_msg(msg.header.stamp, clock_type=self.get_clock().clock_type)
        self.estimate_measured = stamp.nanoseconds / 1e9 if stamp.nanoseconds > 0 else None
        self.fresh_estimate = True
        if not self.active:
            return
        if self.wall_clock:
            self._on_wall_estimate()
        elif self.sample_timer is None:
            self._start_sampling()
            if self.sample_timer is None:
                self.watchdog.reset()  # it starts sampling once /clock has arrived
        elif self.due_since is not None:
            self._run_sample()

    def _once(self, callback) -> WithMessageInfo:
        """The callback of one of the two subscriptions of a reference topic: ``callback(msg)``
        for the first delivery of each message only (:class:`FirstDelivery`, by its message info)."""
        def first_delivery(msg, message_info) -> None:
            if self.reference_once.first(message_info):
                callback(msg)
        return WithMessageInfo(first_delivery)

    def _on_setpoint(self, msg: Float64) -> None:
        value = finite_float(msg.data)
        if value is None:
            self._reject_reference(f"rejected setpoint {msg.data!r}: not a finite number")
            return
        self._set_reference(ReferenceProfile.constant(value), "setpoint")

    def _on_trajectory_raw(self, data: bytes) -> None:
        if len(data) > MAX_TRAJECTORY_BYTES:
            self._reject_reference(f"rejected reference trajectory: {len(data)} bytes, more than the "
                                   f"{MAX_TRAJECTORY_BYTES} of {MAX_TRAJECTORY_POINTS} points")
            return
        self._on_trajectory(deserialize_message(data, JointTrajectory))

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        base = Time.from_msg(msg.header.stamp, clock_type=self.get_clock().clock_type)
        if base.nanoseconds == 0:
            base = self.get_clock().now()
        points = [(RclpyDuration.from_msg(p.time_from_start).nanoseconds / 1e9, p.positions) for p in msg.points]
        try:
            profile = trajectory_profile(base.nanoseconds / 1e9, points)
        except ValueError as exc:
            self._reject_reference(f"rejected reference trajectory: {exc}")
            return
        self._set_reference(profile, f"trajectory ({len(points)} points)")

    def _reject_reference(self, reason: str) -> None:
        """A reference that cannot be used: the previous one stays; the reason is logged
        (throttled) and published on /diagnostics (WARN)."""
        self.references_rejected += 1
        self.get_logger().warning(reason + "; keeping the previous reference", throttle_duration_sec=1.0)
        self._reference_status(DiagnosticStatus.WARN, reason, {})

    def _set_reference(self, profile: ReferenceProfile, source: str) -> None:
        self.reference = profile
        sup = self.supervisor
        warning = sup.set_reference(profile) if sup is not None else ""
        if warning:
            self.get_logger().warning(warning, throttle_duration_sec=1.0)
        self.reference_source = source
        self.references_received += 1
        levels = (sup.reference if sup is not None else profile).levels
        self._reference_status(DiagnosticStatus.WARN if warning else DiagnosticStatus.OK, warning or "reference received",
                               {"reference_levels_m": list(levels)})

    def _reference_status(self, level: bytes, message: str, values: dict) -> None:
        """A reference status goes out at once, or, within REFERENCE_STATUS_PERIOD of the last
        one (a flood of references), the newest of them when the period is over."""
        values = {"reference_source": self.reference_source, "references_received": self.references_received,
                  "references_rejected": self.references_rejected, **values}
        self._pending_reference_status = (level, message, values)
        if time.monotonic() - self._reference_status_sent >= REFERENCE_STATUS_PERIOD:
            self._flush_reference_status()
        elif self.reference_status_timer.is_canceled():
            self.reference_status_timer.reset()  # the newest one goes out once the period is over

    def _flush_reference_status(self) -> None:
        self.reference_status_timer.cancel()
        if self._pending_reference_status is not None:
            self._reference_status_sent = time.monotonic()
            self._publish_status(*self._pending_reference_status)
            self._pending_reference_status = None

    # -- timing of the sample on wall time -------------------------------------------------
    def _on_wall_estimate(self) -> None:
        if self.schedule.on_estimate(time.monotonic()):
            self._run_sample()
        self._arm_wall_deadline()

    def _on_wall_deadline(self) -> None:
        self.schedule.on_deadline(time.monotonic())
        self._run_sample()
        self._arm_wall_deadline()

    def _arm_wall_deadline(self) -> None:
        """One shot at the schedule's next deadline."""
        delay = max(self.schedule.deadline() - time.monotonic(), MIN_TIMER_DELAY)
        self.deadline_timer.timer_period_ns = round(delay * 1e9)
        self.deadline_timer.reset()

    # -- timing of the sample on sim time ----------------------------------------------------
    def _on_sample_timer(self) -> None:
        if self.fresh_estimate:
            self._run_sample()
        elif self.due_since is None:
            # On wall time the estimate is expected SAMPLE_LEAD*T_s after the tick, and the
            # wait counts from then; on sim time the clock does not move while it is awaited.
            lead = 0.0 if self.get_clock().ros_time_is_active else SAMPLE_LEAD * self.tank.T_s
            self.due_since = time.monotonic() + lead
            self.watchdog.reset()

    def _start_sampling(self) -> None:
        """The first estimate starts the sample timer (so it runs in phase with the
        measurements). Under sim time, not before the node clock has its first /clock:
        until then it reads 0 and would stamp and time the sample wrongly."""
        if self.first_clock is None and self.get_clock().ros_time_is_active:
            return  # the watchdog tries again once /clock has arrived
        now = self.get_clock().now()
        if self.first_clock is not None and now < self.first_clock:
            return  # the time source has not applied that /clock yet
        self.estimate_time = max(self.estimate_time, now)
        # The sample timer runs SAMPLE_LEAD*T_s ahead of the estimates: each sample falls
        # due just before its estimate, which is then solved the moment it arrives.
        self.sample_timer = self.create_timer((1.0 - SAMPLE_LEAD) * self.tank.T_s, self._on_first_tick)
        self._run_sample()

    def _on_first_tick(self) -> None:
        self.destroy_timer(self.sample_timer)
        self.sample_timer = self.create_timer(self.tank.T_s, self._on_sample_timer)
        self._on_sample_timer()

    def _on_clock(self, msg: ClockMsg) -> None:
        if self.first_clock is None:
            self.first_clock = Time.from_msg(msg.clock, clock_type=self.get_clock().clock_type)
            self.destroy_subscription(self.clock_subscription)  # only the first one is needed

    def _on_watchdog(self) -> None:
        """Sim time, every WATCHDOG_PERIOD wall s while something is awaited: /clock before
        the first sample, or the estimate of a sample that has fallen due (at most
        estimate_wait s); then it stops."""
        if self.sample_timer is None and self.estimate is not None:
            self._start_sampling()
        if self.due_since is not None and time.monotonic() - self.due_since >= self.parameter_values["estimate_wait"]:
            self._run_sample()
        if self.sample_timer is not None and self.due_since is None:
            self.watchdog.cancel()

    # -- the sample: one call to the supervisor, then messages out -------------------------
    def _run_sample(self) -> None:
        self.due_since = None
        self.fresh_estimate = False
        now = self.get_clock().now()
        age = math.inf if self.estimate_time is None else (now - self.estimate_time).nanoseconds / 1e9
        decision = self.supervisor.step(now.nanoseconds / 1e9, self.estimate, age, self.estimate_measured)
        self.sampled = True
        if decision.mode_event:
            self._mode_changed(decision.mode_event, self.supervisor.mode)
        # On wall time the flow goes out first (the loop's latency). On sim time the plant
        # advances on inlet_flow: everything else of this sample goes out first, so that each
        # message of sample k is published before /clock = t_{k+1}.
        if self.wall_clock:
            self.pub_flow.publish(Float64(data=decision.u))
        self._publish_prediction(decision)
        self._publish_decision(now, age, decision)
        if not self.wall_clock:
            self.pub_flow.publish(Float64(data=decision.u))
        self._follow_operator()

    def _publish_decision(self, now: Time, age: float, decision: Decision) -> None:
        if not listened(self.pub_diagnostics):
            self._mode_event = ""  # gone with the status, as if published to no one
            return
        solution, sup = decision.solution, self.supervisor
        values = {"t_s": now.nanoseconds / 1e9, "mode": sup.mode, "status": solution.status,
                  "solver_status": solution.solver_status, "solve_time_s": solution.solve_time,
                  "iterations": solution.iterations, "cost": solution.cost, "estimate_age_s": age,
                  "inlet_flow_m3s": decision.u, "previous_input_m3s": decision.u_prev,
                  "reference_m": decision.reference, "level_estimate_m": decision.level_estimate,
                  "disturbance_estimate_m3s": decision.disturbance_estimate,
                  "reference_source": self.reference_source, "fallbacks": sup.fallbacks, "lifecycle_state": "active"}
        if sup.mode == MANUAL:
            values["manual_flow_m3s"] = sup.manual_flow
        if self._mode_event:
            values["mode_event"], self._mode_event = self._mode_event, ""
        self._publish_status(LEVELS[decision.severity], solution.status, values)

    def _on_idle_status(self) -> None:
        """Until the first sample since activate, say every STARTUP_STATUS_PERIOD s what the
        controller waits for: its activation, a reference, an estimate stream, its outputs
        reaching every discovered subscription and the nodes of ``wait_for_subscribers``."""
        if self.sampled:
            self.idle_timer.cancel()
        else:
            state = self.lifecycle_state()
            outputs = (self.pub_flow, self.pub_prediction, self.pub_mode, self.pub_diagnostics)
            message = ("waiting for the first state estimate" if self.active
                       else f"lifecycle state {state}: not commanding")
            self._publish_status(DiagnosticStatus.WARN, message,
                                 {"lifecycle_state": state, "mode": self.parameter_values["mode"],
                                  "reference_source": self.reference_source,
                                  "estimate_connected": self.sub_estimate.get_publisher_count() > 0
                                  and publishers_matched(self),
                                  "outputs_connected": publishers_matched(self) and subscribed_by(
                                      self, outputs, self.parameter_values["wait_for_subscribers"])})

    def _publish_prediction(self, decision: Decision) -> None:
        """The predicted levels h_k, k = 0..N, as points at time_from_start = k*T_s."""
        if not listened(self.pub_prediction):
            return
        msg, levels = self.prediction, decision.solution.levels
        if len(msg.points) != len(levels):
            T_s_ns = RclpyDuration(seconds=self.tank.T_s).nanoseconds
            msg.points = [JointTrajectoryPoint(time_from_start=RclpyDuration(nanoseconds=k * T_s_ns).to_msg())
                          for k in range(len(levels))]
        for point, level in zip(msg.points, levels):
            point.positions = [float(level)]
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_prediction.publish(msg)

    def _publish_status(self, level: bytes, message: str, values: dict) -> None:
        if not listened(self.pub_diagnostics):
            return
        status = diagnostic_status(self.get_fully_qualified_name(), "MPC", level, message, values)
        self.pub_diagnostics.publish(diagnostic_array(self, status))


def main(args: list[str] | None = None) -> int:
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
