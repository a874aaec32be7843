"""ROS 2 lifecycle node ``estimator``: the offset-free estimators of both design models.

On every measurement it runs both filters (so a controller switch is bumpless):
propagate with the inlet flow applied over the past sample (``applied_inlet_flow``,
which the plant publishes just before each ``level``; a measurement waits for it
at most ``input_wait`` wall seconds), then correct with the measured level.
Publishes ``state_estimate`` (sensor_msgs/JointState, positions named
``nonlinear.level`` [m], ``nonlinear.disturbance`` [m^3/s], ``linear.level``,
``linear.disturbance``, ``applied_inlet_flow`` [m^3/s]; header.stamp: when the level it
was corrected with was measured) and, for the design model
of the controller's active mode (``controller_mode``), ``level_estimate`` and
``disturbance_estimate`` (std_msgs/Float64).

Impossible data (NaN, inf, a level outside [0, h_max], a flow outside the input
bounds) is rejected with a throttled warning and counted on ``/diagnostics``;
the last good estimate is kept, and marked stale after ``stale_after`` seconds
without a good measurement. A sample whose level is rejected or missing is still
predicted with its applied flow (no correction, nothing published), so no sample
interval is skipped when measurements return; of several levels that arrive
without an applied flow between them (duplicates, a burst) only the newest is used.

Lifecycle (:class:`tank_plant.ros.lifecycle.ManagedNode`; ``autostart``, read-only, true by
default, configures and activates at start): ``configure`` builds the filters (the MHE's
solver); ``activate`` starts them afresh (the first measurement after it starts them, as at
start-up) and starts estimating and publishing (lifecycle publishers); ``deactivate`` stops
both: measurements are not used, nothing is published (the controller's estimate goes stale
after its ``estimate_timeout``: safe input); ``cleanup`` frees the filters; ``shutdown``.
/diagnostics says the state (``lifecycle_state``).
"""
from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.time import Time
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String

from tank_estimator.estimators import ESTIMATOR_METHODS, make_estimators
from tank_estimator.filters import EstimatorTuning
from tank_estimator.mhe import MHESettings
from tank_estimator.pairing import PairingResult, SamplePairing
from tank_plant.estimate import StateEstimate
from tank_plant.modes import MANUAL, design_model
from tank_plant.params import package_config, read_parameter_files
from tank_plant.ros.diagnostics import STARTUP_STATUS_PERIOD, STATUS_PERIOD, diagnostic_array, diagnostic_status
from tank_plant.ros.graph import publishers_matched, subscribed_by
from tank_plant.ros.delivery import WithMessageInfo
from tank_plant.ros.lifecycle import AUTOSTART, ManagedNode
from tank_plant.ros.names import DATA_QOS, DEFAULT_NAMESPACE, LATCHED_QOS, Topics
from tank_plant.ros.outputs import listened
from tank_plant.ros.parameters import accepted, declare_parameters, declare_tank_parameters, rejected
from tank_plant.table import Setting
from tank_plant.ros.runner import run_node

#: How often a measurement's wait for its applied flow is checked [wall s] (only while one waits).
INPUT_WAIT_PERIOD = 0.01

ESTIMATOR_SPECS = [
    Setting("estimator.method", "estimator of the nonlinear design model: ekf | mhe", kind=str,
            choices=ESTIMATOR_METHODS, read_only=True),
    *EstimatorTuning.table().values(), *MHESettings.table().values(),
    Setting("measurement_margin", "measured levels outside [-margin, h_max + margin] are rejected", "m",
            minimum=0.0, maximum=1.0),
    Setting("stale_after", "no good measurement for this long -> estimate stale", "s", minimum=1e-3),
    Setting("input_wait", "wall seconds a measurement waits for the sample's applied flow", "s", minimum=0.0,
            maximum=10.0),
    Setting("wait_for_subscribers", "node names (e.g. recorder) that must subscribe to every topic the estimator "
            "publishes before its status says outputs_connected", read_only=True),
    AUTOSTART,
]


class EstimatorNode(ManagedNode):
    """Offset-free estimation (see the module docstring): the policy is :class:`SamplePairing`."""

    def __init__(self, **kwargs) -> None:
        super().__init__("estimator", namespace=kwargs.pop("namespace", DEFAULT_NAMESPACE), **kwargs)
        self.params = declare_tank_parameters(self)
        defaults = read_parameter_files([package_config("tank_estimator", "estimator.yaml")])
        self.values = declare_parameters(self, ESTIMATOR_SPECS, defaults)
        self.tuning = EstimatorTuning.from_mapping(self.values, source="estimator parameters")
        self.mhe = MHESettings.from_mapping(self.values, source="estimator parameters")
        self.pairing: SamplePairing | None = None  # built by configure, freed by cleanup
        self.active = False
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # The estimates go out only while active.
        self.pub_estimate = self.create_lifecycle_publisher(JointState, Topics.STATE_ESTIMATE, DATA_QOS)
        self.pub_level = self.create_lifecycle_publisher(Float64, Topics.LEVEL_ESTIMATE, DATA_QOS)
        self.pub_disturbance = self.create_lifecycle_publisher(Float64, Topics.DISTURBANCE_ESTIMATE, DATA_QOS)
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, DATA_QOS)
        self.inputs = [self.create_subscription(Float64, Topics.APPLIED_FLOW, self._on_applied_flow, DATA_QOS),
                       self.create_subscription(Float64, Topics.LEVEL, WithMessageInfo(self._on_level), DATA_QOS)]
        self.create_subscription(String, Topics.CONTROLLER_MODE, self._on_mode, LATCHED_QOS)

        # Wall time or sim time, fixed at start-up, as the controller's (the order of the outputs).
        self.wall_clock = not self.get_clock().ros_time_is_active
        self.active_model = design_model("nmpc")
        self.last_good: Time | None = None  # node-clock time of the last estimate
        # Node-clock time of the newest level the pairing took: the stamp of the estimate made with it.
        self.measured_at: Time | None = None
        self._last_problem = ""
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.wait_timer = self.create_timer(INPUT_WAIT_PERIOD, self._on_wait_timer, clock=steady, autostart=False)
        # Every STARTUP_STATUS_PERIOD s until the inputs are connected, then every STATUS_PERIOD s.
        self.status_timer = self.create_timer(STARTUP_STATUS_PERIOD, self._publish_diagnostics, clock=steady)
        self.status_connected = False  # a status said inputs and outputs connected
        self.start(self.values["autostart"])
        self.get_logger().info(f"estimator ready ({self.lifecycle_state()}): {self.values['estimator.method'].upper()} "
                               "(nonlinear) and KF (linear) on (level, disturbance)")

    # -- lifecycle ---------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            estimators = make_estimators(self.params, self.tuning, self.values["estimator.method"], self.mhe)
        except (ValueError, RuntimeError) as exc:
            self.get_logger().error(f"configure failed: {exc}")
            return TransitionCallbackReturn.FAILURE
        self.pairing = SamplePairing(self.params, estimators, self.values["measurement_margin"])
        self.get_logger().info("configured: filters built")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        for f in self.pairing.filters.values():
            f.tuning = self.tuning
            f.reset()
        self.pairing = SamplePairing(self.params, self.pairing.filters, self.values["measurement_margin"])
        self.last_good = self.measured_at = None
        self.active = True
        self.get_logger().info("active: estimating from the next measurement")
        return super().on_activate(state)  # the lifecycle publishers

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.wait_timer.cancel()
        self.get_logger().warning("inactive: no estimates (the controller's goes stale after its estimate_timeout)")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.pairing = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.active = False
        self.wait_timer.cancel()
        self.pairing = None
        return super().on_deactivate(state)  # the lifecycle publishers off (from active)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self.on_shutdown(state)

    # -- parameters ------------------------------------------------------------------
    def _on_set_parameters(self, parameters: list[Parameter]):
        values = dict(self.values)
        values.update({p.name: p.value for p in parameters})
        try:
            tuning = EstimatorTuning.from_mapping(values, source="estimator parameters")
        except ValueError as exc:
            return rejected(str(exc))
        self.values, self.tuning = values, tuning
        if self.pairing is not None:
            self.pairing.measurement_margin = values["measurement_margin"]
            for f in self.pairing.filters.values():
                f.tuning = tuning
        return accepted()

    # -- inputs: messages in, one call, messages out ------------------------------------
    def _on_mode(self, msg: String) -> None:
        if msg.data == MANUAL:  # the operator's flow: the filter of the mode before it stays
            return
        try:
            self.active_model = design_model(msg.data)
        except ValueError as exc:
            self._handle(PairingResult(problem=f"ignored controller mode: {exc}"))

    def _on_applied_flow(self, msg: Float64) -> None:
        if self.active:
            self._handle(self.pairing.applied_flow(msg.data))

    def _on_level(self, msg: Float64, message_info: dict) -> None:
        if not self.active:
            return
        rejected = self.pairing.rejected_measurements
        result = self.pairing.level(msg.data, time.monotonic())
        if self.pairing.rejected_measurements == rejected:
            self.measured_at = self._measurement_time(message_info)
        self._handle(result)

    def _measurement_time(self, message_info: dict) -> Time:
        """When the level was measured: on wall time the time the plant published it (its DDS
        source timestamp, on the system clock as the node clock; a message that waited in a
        queue keeps it), on sim time the node clock now (the sim clock stands while a lockstep
        sample is worked through)."""
        published = message_info.get("source_timestamp") or 0
        if self.wall_clock and published > 0:
            return Time(nanoseconds=published, clock_type=self.get_clock().clock_type)
        return self.get_clock().now()

    def _on_wait_timer(self) -> None:
        if self.active:
            self._handle(self.pairing.expire(time.monotonic(), self.values["input_wait"]))

    def _handle(self, result: PairingResult) -> None:
        if result.problem:
            self._last_problem = result.problem
            self.get_logger().warning(result.problem, throttle_duration_sec=1.0)
        if result.estimate is not None:
            self.last_good = self.get_clock().now()
            self._publish_estimate(result.estimate)
        # The wait timer runs only while a measurement waits for its flow: a fleet of
        # estimators in one process does not wake up for nothing.
        if self.pairing.waiting is None:
            self.wait_timer.cancel()
        elif self.wait_timer.is_canceled():
            self.wait_timer.reset()

    # -- outputs -------------------------------------------------------------------------
    def _publish_estimate(self, estimate: StateEstimate) -> None:
        msg = JointState()
        # Stamped with its measurement's time, as the data it describes: a controller can tell
        # an estimate that lags behind its last command (tank_mpc.supervisor).
        msg.header.stamp = (self.measured_at or self.get_clock().now()).to_msg()
        fields = estimate.fields()
        msg.name, msg.position = [n for n, _ in fields], [v for _, v in fields]
        # The controller's sample waits for state_estimate. On wall time it goes out first (the
        # loop's latency); on sim time last, so that every message of this sample is out before
        # the sample ends (in lockstep the next /clock follows the flow it brings about).
        if self.wall_clock:
            self.pub_estimate.publish(msg)
        if listened(self.pub_level):
            self.pub_level.publish(Float64(data=estimate.level[self.active_model]))
        if listened(self.pub_disturbance):
            self.pub_disturbance.publish(Float64(data=estimate.disturbance[self.active_model]))
        if not self.wall_clock:
            self.pub_estimate.publish(msg)

    def estimate_age(self) -> float:
        if self.last_good is None:
            return math.inf
        return (self.get_clock().now() - self.last_good).nanoseconds / 1e9

    def _publish_diagnostics(self) -> None:
        if not listened(self.pub_diagnostics):
            # No one to tell and no one waiting for the connected status: the regular period
            # (a status that someone gets goes back to the start-up period until connected).
            self.status_timer.timer_period_ns = int(STATUS_PERIOD * 1e9)
            self._last_problem = ""
            return
        age = self.estimate_age()
        stale = age > self.values["stale_after"]
        state = self.lifecycle_state()
        if not self.active:
            level, message = DiagnosticStatus.WARN, f"lifecycle state {state}: not estimating"
        elif self.last_good is None:
            level, message = DiagnosticStatus.WARN, "no measurement yet"
        elif stale:
            level, message = DiagnosticStatus.ERROR, f"estimate stale: no good measurement for {age:.1f} s"
        elif self._last_problem:
            level, message = DiagnosticStatus.WARN, self._last_problem
        else:
            level, message = DiagnosticStatus.OK, "ok"
        p = self.pairing
        counts = {"measurements": p.measurements, "rejected_measurements": p.rejected_measurements,
                  "rejected_inlet_flows": p.rejected_flows, "superseded_measurements": p.superseded_measurements,
                  "predicted_samples": p.predicted_samples} if p is not None else {}
        estimate = p.estimate() if p is not None else None
        matched = publishers_matched(self)
        inputs = matched and all(s.get_publisher_count() > 0 for s in self.inputs)
        outputs = matched and subscribed_by(self, (self.pub_estimate, self.pub_level, self.pub_disturbance,
                                                   self.pub_diagnostics), self.values["wait_for_subscribers"])
        status = diagnostic_status(
            self.get_fully_qualified_name(), "offset-free estimator", level, message,
            {"lifecycle_state": state, "active_design_model": self.active_model,
             "level_estimate_m": estimate.level[self.active_model] if estimate is not None else math.nan,
             "disturbance_estimate_m3s": estimate.disturbance[self.active_model] if estimate is not None else math.nan,
             "estimate_age_s": age, "stale": stale, **counts,
             "inputs_connected": inputs, "outputs_connected": outputs},
        )
        self.pub_diagnostics.publish(diagnostic_array(self, status))
        self.status_connected = self.status_connected or (inputs and outputs)
        self.status_timer.timer_period_ns = int((STATUS_PERIOD if self.status_connected else STARTUP_STATUS_PERIOD) * 1e9)
        self._last_problem = ""


#: The estimator's executor without ``--executor``: rclpy's EventsExecutor. Its inputs are the
#: plant's two messages per sample (the applied flow, then the level) and the estimate waits
#: for both; the SingleThreadedExecutor rebuilds its wait set in Python for each, and the
#: level-to-estimate hop took 2.3 ms (median by the messages' source timestamps, T_s = 0.1 s)
#: against 1.6 ms. Under a burst of levels its estimates lag behind its queue; they carry the
#: time of their measurement, by which the controller tells them from current ones.
DEFAULT_EXECUTOR = "events"


def main(args: list[str] | None = None) -> int:
    return run_node(EstimatorNode, args, default_executor=DEFAULT_EXECUTOR)


if __name__ == "__main__":
    raise SystemExit(main())
