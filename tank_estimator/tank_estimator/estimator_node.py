"""ROS 2 node ``estimator``: the offset-free estimators of both design models.

On every measurement it runs both filters (so a controller switch is bumpless):
propagate with the inlet flow applied over the past sample (``applied_inlet_flow``,
which the plant publishes just before each ``level``; a measurement waits for it
at most ``input_wait`` wall seconds), then correct with the measured level.
Publishes ``state_estimate`` (sensor_msgs/JointState, positions named
``nonlinear.level`` [m], ``nonlinear.disturbance`` [m^3/s], ``linear.level``,
``linear.disturbance``, ``applied_inlet_flow`` [m^3/s]) and, for the design model
of the controller's active mode (``controller_mode``), ``level_estimate`` and
``disturbance_estimate`` (std_msgs/Float64).

Impossible data (NaN, inf, a level outside [0, h_max], a flow outside the input
bounds) is rejected with a throttled warning and counted on ``/diagnostics``;
the last good estimate is kept, and marked stale after ``stale_after`` seconds
without a good measurement. A sample whose level is rejected or missing is still
predicted with its applied flow (no correction, nothing published), so no sample
interval is skipped when measurements return; of several levels that arrive
without an applied flow between them (duplicates, a burst) only the newest is used.
"""
from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from tank_estimator.filters import TUNING_NAMES, EstimatorTuning, make_filter
from tank_plant.params import package_config, read_parameter_files
from tank_plant.ros_interface import (
    APPLIED_FLOW_FIELD, DATA_QOS, DEFAULT_NAMESPACE, ESTIMATE_FIELDS, EVENT_QOS, LATCHED_QOS, ParameterSpec, Topics,
    accepted, declare_parameters, declare_tank_parameters, diagnostic_array, diagnostic_status, finite_float, publishers_matched, rejected, run_node,
)

#: The design model of each controller mode.
MODE_MODELS = {"nmpc": "nonlinear", "lmpc": "linear"}
FLOW_TOLERANCE = 1e-9

ESTIMATOR_SPECS = [
    ParameterSpec(TUNING_NAMES["q_h"], "process noise of the level Q_w[0,0] [m^2]", minimum=0.0),
    ParameterSpec(TUNING_NAMES["q_d"], "process noise of the disturbance Q_w[1,1] [(m^3/s)^2]", minimum=0.0),
    ParameterSpec(TUNING_NAMES["R"], "measurement noise variance R [m^2]", minimum=1e-12),
    ParameterSpec(TUNING_NAMES["p0_h"], "initial covariance of the level [m^2]", minimum=0.0, read_only=True),
    ParameterSpec(TUNING_NAMES["p0_d"], "initial covariance of the disturbance [(m^3/s)^2]", minimum=0.0, read_only=True),
    ParameterSpec(TUNING_NAMES["d0"], "initial disturbance estimate [m^3/s]", minimum=-1.0, maximum=1.0, read_only=True),
    ParameterSpec("measurement_margin", "measured levels outside [-margin, h_max + margin] are rejected [m]", minimum=0.0, maximum=1.0),
    ParameterSpec("stale_after", "no good measurement for this long -> estimate stale [s]", minimum=1e-3),
    ParameterSpec("input_wait", "wall seconds a measurement waits for the sample's applied flow", minimum=0.0, maximum=10.0),
]
TUNABLE = {TUNING_NAMES["q_h"], TUNING_NAMES["q_d"], TUNING_NAMES["R"]}


class EstimatorNode(Node):
    """Offset-free estimation (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__("estimator", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        self.params = declare_tank_parameters(self)
        defaults = read_parameter_files([package_config("tank_estimator", "estimator.yaml")])
        self.values = declare_parameters(self, ESTIMATOR_SPECS, defaults)
        self.tuning = EstimatorTuning.from_mapping(self.values, source="estimator parameters")
        self.filters = {model: make_filter(model, self.params, self.tuning) for model in ESTIMATE_FIELDS}
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.pub_estimate = self.create_publisher(JointState, Topics.STATE_ESTIMATE, DATA_QOS)
        self.pub_level = self.create_publisher(Float64, Topics.LEVEL_ESTIMATE, DATA_QOS)
        self.pub_disturbance = self.create_publisher(Float64, Topics.DISTURBANCE_ESTIMATE, DATA_QOS)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, EVENT_QOS)
        self.inputs = [self.create_subscription(Float64, Topics.APPLIED_FLOW, self._on_applied_flow, DATA_QOS),
                       self.create_subscription(Float64, Topics.LEVEL, self._on_level, DATA_QOS)]
        self.create_subscription(String, Topics.CONTROLLER_MODE, self._on_mode, LATCHED_QOS)

        self.active_model = MODE_MODELS["nmpc"]
        self.initialised = False  # a first measurement has been used
        self.pending_flow: float | None = None  # applied flow received since the last measurement
        self.last_flow: float | None = None  # the flow the filters were last propagated with
        self.waiting: tuple[float, float] | None = None  # (measured level, wall time it arrived)
        self.last_good_ns: int | None = None
        self.rejected_measurements = 0
        self.rejected_flows = 0
        self.superseded_measurements = 0  # a newer level arrived before the applied flow of the older
        self.predicted_samples = 0  # samples propagated without a measurement
        self.measurements = 0
        self._warned_at = 0.0
        self._last_problem = ""
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.01, self._on_wait_timer, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.get_logger().info("estimator ready: EKF (nonlinear) and KF (linear) on (level, disturbance)")

    # -- parameters ------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Parameter]):
        values = dict(self.values)
        values.update({p.name: p.value for p in parameters})
        try:
            tuning = EstimatorTuning.from_mapping(values, source="estimator parameters")
        except ValueError as exc:
            return rejected(str(exc))
        self.values, self.tuning = values, tuning
        for f in self.filters.values():
            f.tuning = tuning
        return accepted()

    # -- inputs ------------------------------------------------------------------------
    def _problem(self, text: str) -> None:
        self._last_problem = text
        now = time.monotonic()
        if now - self._warned_at >= 1.0:
            self._warned_at = now
            self.get_logger().warning(text)

    def _on_mode(self, msg: String) -> None:
        if msg.data in MODE_MODELS:
            self.active_model = MODE_MODELS[msg.data]
        else:
            self._problem(f"ignored unknown controller mode {msg.data!r}")

    def _on_applied_flow(self, msg: Float64) -> None:
        value = finite_float(msg.data)
        p = self.params
        if value is None or not p.q_min - FLOW_TOLERANCE <= value <= p.q_max + FLOW_TOLERANCE:
            self.rejected_flows += 1
            self._problem(f"rejected applied inlet flow {msg.data!r} (bounds [{p.q_min}, {p.q_max}] m^3/s)")
            return
        if self.pending_flow is not None:  # the last sample's measurement never came: predict through it
            self._predict(self.pending_flow)
        self.pending_flow = value
        if self.waiting is not None:
            y, _ = self.waiting
            self.waiting = None
            self._update(y)

    def _on_level(self, msg: Float64) -> None:
        value = finite_float(msg.data)
        margin = self.values["measurement_margin"]
        if value is None or not -margin <= value <= self.params.h_max + margin:
            self.rejected_measurements += 1
            self._problem(f"rejected measured level {msg.data!r}: not a finite level in "
                          f"[{-margin}, {self.params.h_max + margin}] m")
            if self.pending_flow is not None:  # its sample's flow: predict through the sample, no correction
                self._predict(self.pending_flow)
            return
        if self.pending_flow is None:
            if self.waiting is not None:  # no flow since the last one (duplicates, a burst): the newer supersedes it
                self.superseded_measurements += 1
                self._problem("more than one measured level per applied flow: kept only the newest")
            self.waiting = (value, time.monotonic())
            return
        self._update(value)

    def _on_wait_timer(self) -> None:
        if self.waiting is not None and time.monotonic() - self.waiting[1] >= self.values["input_wait"]:
            y, _ = self.waiting
            self.waiting = None
            self._update(y)

    # -- the update ----------------------------------------------------------------------
    def _predict(self, flow: float) -> None:
        """A sample without a usable measurement: propagate with its applied flow only (the
        published estimate stays the last good one and ages towards stale)."""
        self.pending_flow = None
        if self.initialised:
            for f in self.filters.values():
                f.propagate(flow)
            self.predicted_samples += 1
        self.last_flow = flow

    def _update(self, y: float) -> None:
        flow = self.pending_flow if self.pending_flow is not None else self.last_flow
        self.pending_flow = None
        for f in self.filters.values():
            if self.initialised and flow is not None:
                f.propagate(flow)
            f.correct(y, applied_flow=flow)
        self.initialised = True
        self.last_flow = flow
        self.measurements += 1
        self.last_good_ns = self.get_clock().now().nanoseconds
        self._publish_estimate()

    def _publish_estimate(self) -> None:
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        names, values = [], []
        for model, (level_name, disturbance_name) in ESTIMATE_FIELDS.items():
            names += [level_name, disturbance_name]
            values += [self.filters[model].level, self.filters[model].disturbance]
        if self.last_flow is not None:
            names.append(APPLIED_FLOW_FIELD)
            values.append(self.last_flow)
        msg.name, msg.position = names, values
        self.pub_estimate.publish(msg)
        active = self.filters[self.active_model]
        self.pub_level.publish(Float64(data=active.level))
        self.pub_disturbance.publish(Float64(data=active.disturbance))

    def estimate_age(self) -> float:
        if self.last_good_ns is None:
            return math.inf
        return (self.get_clock().now().nanoseconds - self.last_good_ns) / 1e9

    def _publish_diagnostics(self) -> None:
        age = self.estimate_age()
        stale = age > self.values["stale_after"]
        if self.last_good_ns is None:
            level, message = DiagnosticStatus.WARN, "no measurement yet"
        elif stale:
            level, message = DiagnosticStatus.ERROR, f"estimate stale: no good measurement for {age:.1f} s"
        elif self._last_problem:
            level, message = DiagnosticStatus.WARN, self._last_problem
        else:
            level, message = DiagnosticStatus.OK, "ok"
        active = self.filters[self.active_model]
        status = diagnostic_status(
            self.get_fully_qualified_name(), "offset-free estimator", level, message,
            {"active_design_model": self.active_model, "level_estimate_m": active.level,
             "disturbance_estimate_m3s": active.disturbance, "estimate_age_s": age, "stale": stale,
             "measurements": self.measurements, "rejected_measurements": self.rejected_measurements,
             "rejected_inlet_flows": self.rejected_flows, "superseded_measurements": self.superseded_measurements,
             "predicted_samples": self.predicted_samples,
             "inputs_connected": all(s.get_publisher_count() > 0 for s in self.inputs) and publishers_matched(self)},
        )
        self.pub_diagnostics.publish(diagnostic_array(self, status))
        self._last_problem = ""


def main(args: list[str] | None = None) -> int:
    return run_node(EstimatorNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
