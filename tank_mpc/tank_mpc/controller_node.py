"""ROS 2 node ``controller``: NMPC or LMPC on a timer of ``sample_time``.

Each sample it takes the latest ``state_estimate`` (the filter of its design
model, and the flow applied over the past sample as u_{-1}), the reference
preview r(t + k*T_s) from ``reference_trajectory`` (trajectory_msgs/JointTrajectory,
positions[0] = level [m], absolute time = header.stamp + time_from_start, a zero
stamp meaning "from receipt"; the level holds between points) or a constant
``setpoint`` (std_msgs/Float64), whichever came last; solves; publishes
``inlet_flow`` [m^3/s], ``predicted_level`` and a status on ``/diagnostics``.

The sample timer starts with the first estimate, a quarter of a sample ahead of
the measurements: each sample falls due just before its estimate and is solved as
soon as the estimate arrives (at most ``estimate_wait`` wall seconds later, else
with the last one). ``mode`` (nmpc | lmpc) switches at run time,
bumplessly: the new controller starts from the applied input under the same rate
limit. Fallbacks, reported on /diagnostics: a failed solve applies the shifted
previous plan (at most N samples), then the other controller, then holds the
input. A stale estimate (older than ``estimate_timeout``) or none moves the
input, rate-limited, to the open-loop flow that holds the reference
(k_v*sqrt(r) - d), and reports ERROR.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from std_msgs.msg import Float64, String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tank_mpc.base import RecedingHorizonController
from tank_mpc.lmpc import LMPC
from tank_mpc.nmpc import NMPC, SOLVERS
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import SETTING_NAMES, MPCSettings, MPCSolution, safe_input
from tank_plant.model import steady_state_flow
from tank_plant.params import package_config, read_parameter_files
from tank_plant.ros_interface import (
    APPLIED_FLOW_FIELD, COMMAND_QOS, DATA_QOS, FirstDelivery, DEFAULT_NAMESPACE, ESTIMATE_FIELDS, EVENT_QOS, LATCHED_QOS, ParameterSpec, Topics,
    accepted, check_choices, declare_parameters, declare_tank_parameters, diagnostic_array, diagnostic_status, finite_float, publishers_matched, rejected, run_node,
)

MODES = ("nmpc", "lmpc")
DESIGN_MODEL = {"nmpc": "nonlinear", "lmpc": "linear"}
WATCHDOG_PERIOD = 0.005
#: The sample timer fires this fraction of T_s before the estimate of the sample is due.
SAMPLE_LEAD = 0.25
#: As rclpy's own time source subscribes to /clock.
CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)

_DESCRIPTIONS = {
    "N": "prediction horizon N [samples]", "Q_x": "tracking weight Q_x [1/m^2]",
    "Q_u": "input-rate weight Q_u [1/(m^3/s)^2]", "dq_min": "lower input-rate bound [m^3/s per sample]",
    "dq_max": "upper input-rate bound [m^3/s per sample]", "h_min": "lower level bound [m]",
    "h_max": "upper level bound [m] (<= tank.height)", "rho_1": "linear weight of the level slack [1/m]",
    "rho_2": "quadratic weight of the level slack [1/m^2]", "nmpc_max_iter": "NMPC iteration limit",
    "nmpc_tol": "NMPC tolerance", "lmpc_max_iter": "LMPC (OSQP) iteration limit",
    "lmpc_tol": "LMPC (OSQP) tolerance, before polishing",
}
_RANGES = {"N": (1, 1000), "nmpc_max_iter": (1, 100000), "lmpc_max_iter": (1, 10**7), "nmpc_tol": (1e-14, 0.5),
           "lmpc_tol": (1e-14, 0.5), "Q_x": (0.0, None), "Q_u": (0.0, None), "rho_1": (0.0, None),
           "rho_2": (0.0, None), "h_min": (0.0, None), "h_max": (0.0, None)}

CONTROLLER_SPECS = [
    ParameterSpec("mode", "controller: nmpc | lmpc (switchable at run time)", choices=MODES),
    ParameterSpec("nmpc.solver", "NMPC solver: sqp (SQP + qpOASES, fastest for N <= 20) | fatrop (structure-exploiting, for long horizons) | ipopt", read_only=True, choices=SOLVERS),
    ParameterSpec("estimate_timeout", "an estimate older than this is stale [s]", minimum=1e-3),
    ParameterSpec("estimate_wait", "wall seconds a sample waits for its estimate", minimum=0.0, maximum=60.0),
] + [ParameterSpec(name, _DESCRIPTIONS[attr], *_RANGES.get(attr, (None, None))) for attr, (name, _) in SETTING_NAMES.items()]


@dataclass
class Estimate:
    level: dict[str, float]  # per design model [m]
    disturbance: dict[str, float]  # per design model [m^3/s]
    applied_flow: float | None  # over the past sample [m^3/s]
    received_ns: int


class ControllerNode(Node):
    """NMPC / LMPC (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("controller", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        self.params = declare_tank_parameters(self)
        defaults = read_parameter_files([package_config("tank_mpc", "controller.yaml")])
        self.values = declare_parameters(self, CONTROLLER_SPECS, defaults)
        self.mode = self.values["mode"]
        self.settings = MPCSettings.from_mapping(self.values, source="controller parameters")
        self.controllers = self._build(self.settings)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.pub_flow = self.create_publisher(Float64, Topics.INLET_FLOW, DATA_QOS)
        self.pub_prediction = self.create_publisher(JointTrajectory, Topics.PREDICTED_LEVEL, EVENT_QOS)
        self.pub_mode = self.create_publisher(String, Topics.CONTROLLER_MODE, LATCHED_QOS)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, EVENT_QOS)
        self.sub_estimate = self.create_subscription(JointState, Topics.STATE_ESTIMATE, self._on_estimate, DATA_QOS)
        # Each reference topic twice: latched, so a controller that starts late still gets the
        # current reference, and volatile, so that `ros2 topic pub` with its default QoS is heard
        # too. A latched publisher reaches both; FirstDelivery takes its message once.
        self.reference_once = FirstDelivery()
        for qos in (LATCHED_QOS, COMMAND_QOS):
            self.create_subscription(Float64, Topics.SETPOINT, self._once(self._on_setpoint), qos)
            self.create_subscription(JointTrajectory, Topics.REFERENCE_TRAJECTORY, self._once(self._on_trajectory), qos)
        self.clock_subscription = self.create_subscription(ClockMsg, Topics.CLOCK, self._on_clock, CLOCK_QOS)

        self.estimate: Estimate | None = None
        self.fresh_estimate = False  # an estimate arrived since the last sample was solved
        self.due_since: float | None = None  # wall time the estimate of the due sample is expected
        self.sample_timer = None
        self.clock_seen_ns: int | None = None  # time of the first /clock message (sim time)
        self.reference: ReferenceProfile | None = None
        self.reference_source = "none"
        self.last_flow: float | None = None
        self.consecutive_failures = 0
        self.fallbacks = 0
        self.samples = 0
        self._warned_at = 0.0
        self._mode_event = ""
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(WATCHDOG_PERIOD, self._on_watchdog, clock=steady)
        self.create_timer(1.0, self._on_idle_status, clock=steady)
        self.pub_mode.publish(String(data=self.mode))
        self.get_logger().info(f"controller ready: mode={self.mode}, N={self.settings.N}, T_s={self.params.T_s} s")

    # -- controllers and parameters --------------------------------------------------------
    def _build(self, settings: MPCSettings) -> dict[str, RecedingHorizonController]:
        return {"nmpc": NMPC(self.params, settings, solver=self.values["nmpc.solver"]),
                "lmpc": LMPC(self.params, settings)}

    def _on_set_parameters(self, parameters: list[Parameter]):
        values = dict(self.values)
        for p in parameters:
            reason = check_choices(CONTROLLER_SPECS, p.name, p.value)
            if reason:
                return rejected(reason)
            values[p.name] = p.value
        try:
            settings = MPCSettings.from_mapping(values, source="controller parameters")
            settings.check_against(self.params)
            controllers = self._build(settings) if settings != self.settings else self.controllers
        except (ValueError, RuntimeError) as exc:
            return rejected(str(exc))
        old_mode = self.mode
        self.values, self.settings, self.controllers = values, settings, controllers
        if values["mode"] != old_mode:
            self.mode = values["mode"]
            self.controllers[self.mode].reset()
            self.consecutive_failures = 0
            self._mode_event = f"switched {old_mode} -> {self.mode}"
            self.pub_mode.publish(String(data=self.mode))
            self.get_logger().info(self._mode_event)
        return accepted()

    # -- inputs ------------------------------------------------------------------------
    def _warn(self, text: str) -> None:
        now = time.monotonic()
        if now - self._warned_at >= 1.0:
            self._warned_at = now
            self.get_logger().warning(text)

    def _on_estimate(self, msg: JointState) -> None:
        values = dict(zip(msg.name, msg.position))
        levels, disturbances = {}, {}
        for model, (level_name, disturbance_name) in ESTIMATE_FIELDS.items():
            h, d = finite_float(values.get(level_name)), finite_float(values.get(disturbance_name))
            if h is None or d is None:
                self._warn(f"ignored state estimate without finite {level_name}/{disturbance_name}")
                return
            levels[model], disturbances[model] = h, d
        flow = finite_float(values.get(APPLIED_FLOW_FIELD))
        self.estimate = Estimate(levels, disturbances, flow, self.get_clock().now().nanoseconds)
        self.fresh_estimate = True
        if self.sample_timer is None:
            self._start_sampling()
        elif self.due_since is not None:
            self._run_sample()

    def _once(self, callback):
        def take(msg, message_info) -> None:
            if self.reference_once.first(message_info):
                callback(msg)
        return take

    def _on_setpoint(self, msg: Float64) -> None:
        value = finite_float(msg.data)
        if value is None:
            self._reject_reference(f"rejected setpoint {msg.data!r}: not a finite number")
            return
        self._set_reference(ReferenceProfile.constant(value), "setpoint")

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        if not msg.points:
            self._reject_reference("rejected reference trajectory: it has no points")
            return
        base = self.get_clock().now().nanoseconds if (msg.header.stamp.sec, msg.header.stamp.nanosec) == (0, 0) \
            else msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        times, levels = [], []
        for point in msg.points:
            level = finite_float(point.positions[0]) if len(point.positions) else None
            if level is None:
                self._reject_reference("rejected reference trajectory: a point without a finite positions[0] (level)")
                return
            offset = point.time_from_start.sec * 1_000_000_000 + point.time_from_start.nanosec
            times.append((base + offset) / 1e9)
            levels.append(level)
        try:
            profile = ReferenceProfile(times, levels)
        except ValueError as exc:
            self._reject_reference(f"rejected reference trajectory: {exc}")
            return
        self._set_reference(profile, f"trajectory ({len(times)} points)")

    def _reject_reference(self, reason: str) -> None:
        """A reference that cannot be used: the previous one stays; the reason is logged
        (throttled) and published on /diagnostics (WARN)."""
        self._warn(reason + "; keeping the previous reference")
        self._publish_status(DiagnosticStatus.WARN, reason, {"reference_source": self.reference_source})

    def _set_reference(self, profile: ReferenceProfile, source: str) -> None:
        s = self.settings
        level, message = DiagnosticStatus.OK, "reference received"
        if any(not s.h_min <= v <= s.h_max for v in profile.levels):
            message = f"reference received, clipped into the level bounds [{s.h_min}, {s.h_max}] m"
            self._warn(message)
            level, profile = DiagnosticStatus.WARN, profile.clipped(s.h_min, s.h_max)
        self.reference, self.reference_source = profile, source
        self._publish_status(level, message, {"reference_source": source, "reference_levels_m": list(profile.levels)})

    # -- the sample ------------------------------------------------------------------------
    def _on_sample_timer(self) -> None:
        if self.fresh_estimate:
            self._run_sample()
        elif self.due_since is None:
            # On wall time the estimate is expected SAMPLE_LEAD*T_s after the tick, and the
            # wait counts from then; on sim time the clock does not move while it is awaited.
            lead = 0.0 if self.get_clock().ros_time_is_active else SAMPLE_LEAD * self.params.T_s
            self.due_since = time.monotonic() + lead

    def _start_sampling(self) -> None:
        """The first estimate starts the sample timer (so it runs in phase with the
        measurements). Under sim time, not before the node clock has its first /clock:
        until then it reads 0 and would stamp and time the sample wrongly."""
        if self.clock_seen_ns is None and self.get_clock().ros_time_is_active:
            return  # the watchdog tries again once /clock has arrived
        now = self.get_clock().now().nanoseconds
        if self.clock_seen_ns is not None and now < self.clock_seen_ns:
            return  # the time source has not applied that /clock yet
        self.estimate.received_ns = max(self.estimate.received_ns, now)
        # The sample timer runs SAMPLE_LEAD*T_s ahead of the estimates: each sample falls
        # due just before its estimate, which is then solved the moment it arrives.
        self.sample_timer = self.create_timer((1.0 - SAMPLE_LEAD) * self.params.T_s, self._on_first_tick)
        self._run_sample()

    def _on_first_tick(self) -> None:
        self.destroy_timer(self.sample_timer)
        self.sample_timer = self.create_timer(self.params.T_s, self._on_sample_timer)
        self._on_sample_timer()

    def _on_clock(self, msg: ClockMsg) -> None:
        if self.clock_seen_ns is None:
            self.clock_seen_ns = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec

    def _on_watchdog(self) -> None:
        if self.sample_timer is None and self.estimate is not None:
            self._start_sampling()
        if self.due_since is not None and time.monotonic() - self.due_since >= self.values["estimate_wait"]:
            self._run_sample()

    def _run_sample(self) -> None:
        self.due_since = None
        self.fresh_estimate = False
        now_ns = self.get_clock().now().nanoseconds
        t = now_ns / 1e9
        model = DESIGN_MODEL[self.mode]
        est = self.estimate
        age = math.inf if est is None else (now_ns - est.received_ns) / 1e9
        u_prev = self._previous_input(est, model)
        r = None if self.reference is None else self.reference.preview(t, self.settings.N, self.params.T_s)
        if est is None or age > self.values["estimate_timeout"]:
            if self.last_flow is not None:  # a stale estimate's applied flow is as old as it: go on from the last command
                u_prev = self.last_flow
            solution = self._safe_solution(u_prev, r, est, model, "estimate stale" if est else "no estimate")
            level = DiagnosticStatus.ERROR
        elif r is None:
            solution = self._safe_solution(u_prev, None, est, model, "no reference: holding the input")
            level = DiagnosticStatus.WARN
        else:
            solution = self._solve(est.level[model], u_prev, est.disturbance[model], r)
            level = DiagnosticStatus.OK if solution.success else DiagnosticStatus.WARN
        u = solution.u
        if not math.isfinite(u):  # cannot happen (every path is clipped); never publish it
            u = safe_input(u_prev, u_prev, self.params, self.settings)
        self.last_flow = u
        self.samples += 1
        self.pub_flow.publish(Float64(data=u))
        self._publish_prediction(solution)
        values = {"t_s": t, "mode": self.mode, "status": solution.status, "solver_status": solution.solver_status,
                  "solve_time_s": solution.solve_time, "iterations": solution.iterations, "cost": solution.cost,
                  "estimate_age_s": age, "inlet_flow_m3s": u, "previous_input_m3s": u_prev,
                  "reference_m": float(r[0]) if r is not None else math.nan,
                  "level_estimate_m": est.level[model] if est else math.nan,
                  "disturbance_estimate_m3s": est.disturbance[model] if est else math.nan,
                  "reference_source": self.reference_source, "fallbacks": self.fallbacks}
        if self._mode_event:
            values["mode_event"] = self._mode_event
            self._mode_event = ""
        self._publish_status(level, solution.status, values)

    def _previous_input(self, est: Estimate | None, model: str) -> float:
        if est is not None and est.applied_flow is not None:
            return est.applied_flow
        if self.last_flow is not None:
            return self.last_flow
        level = est.level[model] if est is not None else self.params.h_L
        return float(steady_state_flow(level, self.params))

    def _solve(self, x0: float, u_prev: float, d: float, r) -> MPCSolution:
        primary = self.controllers[self.mode]
        solution = primary.solve(x0, u_prev, d, r)
        if solution.success:
            self.consecutive_failures = 0
            return solution
        self.fallbacks += 1
        self.consecutive_failures += 1
        if solution.status.startswith("fallback: shifted") and self.consecutive_failures < self.settings.N:
            return solution
        other_mode = "lmpc" if self.mode == "nmpc" else "nmpc"
        other = self.controllers[other_mode].solve(x0, u_prev, d, r)
        if other.success:
            return MPCSolution(u=other.u, success=False, status=f"fallback: {other_mode}", solver_status=other.solver_status,
                               iterations=other.iterations, cost=other.cost,
                               solve_time=solution.solve_time + other.solve_time, levels=other.levels, inputs=other.inputs)
        u = safe_input(u_prev, u_prev, self.params, self.settings)
        return MPCSolution(u=u, success=False, status="fallback: hold previous input", solver_status=solution.solver_status,
                           iterations=solution.iterations, cost=math.nan, solve_time=solution.solve_time,
                           levels=solution.levels, inputs=solution.inputs)

    def _safe_solution(self, u_prev: float, r, est: Estimate | None, model: str, why: str) -> MPCSolution:
        target = u_prev
        if r is not None and est is not None:
            target = float(steady_state_flow(max(float(r[0]), 0.0), self.params)) - est.disturbance[model]
        u = safe_input(target, u_prev, self.params, self.settings)
        return MPCSolution(u=u, success=False, status=f"safe input: {why}", solver_status="not solved", iterations=0,
                           cost=math.nan, solve_time=0.0, levels=[], inputs=[])

    def _on_idle_status(self) -> None:
        """Until the first sample, say once a second what the controller waits for."""
        if self.samples == 0:
            self._publish_status(DiagnosticStatus.WARN, "waiting for the first state estimate",
                                 {"mode": self.mode, "reference_source": self.reference_source,
                                  "estimate_connected": self.sub_estimate.get_publisher_count() > 0
                                  and publishers_matched(self)})

    def _publish_prediction(self, solution: MPCSolution) -> None:
        msg = JointTrajectory()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.joint_names = ["level"]
        T_ns = int(round(self.params.T_s * 1e9))
        for k, level in enumerate(solution.levels):
            offset = k * T_ns
            msg.points.append(JointTrajectoryPoint(
                positions=[float(level)], time_from_start=Duration(sec=offset // 1_000_000_000, nanosec=offset % 1_000_000_000)))
        self.pub_prediction.publish(msg)

    def _publish_status(self, level: bytes, message: str, values: dict) -> None:
        status = diagnostic_status(self.get_fully_qualified_name(), "MPC", level, message, values)
        self.pub_diagnostics.publish(diagnostic_array(self, status))


def main(args: list[str] | None = None) -> int:
    return run_node(ControllerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
