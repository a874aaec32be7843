r"""The estimator's policy, without rclpy: which measurement goes with which applied flow.

Per sample k the plant reports the flow applied over [t_{k-1}, t_k) and then the measured
level y_k. Each filter (one per design model, :mod:`tank_plant.modes`) is propagated with
that flow and then corrected with y_k; the first measurement starts the filters
(:meth:`OffsetFreeFilter.start`). This is the offline order "correct with y(t), then
propagate with u(t)" shifted by half a sample: the same arithmetic.

* A level waits for its sample's flow (whichever of the two arrives first waits for the
  other); :meth:`SamplePairing.expire` uses it without one after a wait (the caller's
  clock), propagating with the last known flow. It does so on its second call past the
  wait, not its first: a node calls it from a timer, and an executor that wakes up late
  runs the overdue timer before the subscription callbacks of the messages that arrived
  meanwhile, the sample's flow perhaps among them.
* Impossible data is rejected and counted: a level that is not finite or outside
  [-margin, h_max + margin]; a flow that is not finite or outside [q_min, q_max]. A sample
  whose level is rejected or missing is still predicted with its flow (no correction, no
  new estimate), so no sample interval is skipped when measurements return.
* Of several levels without a flow between them (duplicates, a burst) only the newest is used.
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from tank_estimator.filters import OffsetFreeFilter
from tank_plant.estimate import StateEstimate, finite_float
from tank_plant.model import TankParameters

#: A flow may exceed its bounds by this much [m^3/s] (rounding of the plant's mean).
FLOW_TOLERANCE = 1e-9


@dataclass(frozen=True)
class PairingResult:
    """``estimate``: a new estimate to publish, or None; ``problem``: what was wrong, or ''."""

    estimate: StateEstimate | None = None
    problem: str = ""


class SamplePairing:
    """See the module docstring. ``filters``: design model -> its filter."""

    def __init__(self, params: TankParameters, filters: Mapping[str, OffsetFreeFilter],
                 measurement_margin: float = 0.0) -> None:
        self.params, self.filters = params, dict(filters)
        self.measurement_margin = measurement_margin
        self.initialised = False  # a first measurement has been used
        self.pending_flow: float | None = None  # applied flow received since the last measurement
        self.last_flow: float | None = None  # the flow the filters were last propagated with
        self.waiting: tuple[float, float] | None = None  # (level, the caller's time it arrived)
        self.overdue = False  # expire() found the waiting level past its wait once
        self.measurements = 0
        self.rejected_measurements = 0
        self.rejected_flows = 0
        self.superseded_measurements = 0
        self.predicted_samples = 0

    def applied_flow(self, value: object) -> PairingResult:
        """The flow applied over the sample that ends now [m^3/s]."""
        flow, p = finite_float(value), self.params
        if flow is None or not p.q_min - FLOW_TOLERANCE <= flow <= p.q_max + FLOW_TOLERANCE:
            self.rejected_flows += 1
            return PairingResult(problem=f"rejected applied inlet flow {value!r} (bounds [{p.q_min}, {p.q_max}] m^3/s)")
        if self.pending_flow is not None:  # the last sample's measurement never came: predict through it
            self._predict(self.pending_flow)
        self.pending_flow = flow
        if self.waiting is not None:
            y, _ = self.waiting
            self.waiting = None
            return PairingResult(self._update(y))
        return PairingResult()

    def level(self, value: object, now: float = 0.0) -> PairingResult:
        """A measured level [m] at the caller's time ``now`` [s]."""
        y, margin = finite_float(value), self.measurement_margin
        if y is None or not -margin <= y <= self.params.h_max + margin:
            self.rejected_measurements += 1
            if self.pending_flow is not None:  # its sample's flow: predict through the sample, no correction
                self._predict(self.pending_flow)
            return PairingResult(problem=f"rejected measured level {value!r}: not a finite level in "
                                         f"[{-margin}, {self.params.h_max + margin}] m")
        if self.pending_flow is None:
            problem = ""
            if self.waiting is not None:
                self.superseded_measurements += 1
                problem = "more than one measured level per applied flow: kept only the newest"
            self.waiting, self.overdue = (y, now), False
            return PairingResult(problem=problem)
        return PairingResult(self._update(y))

    def expire(self, now: float, wait: float) -> PairingResult:
        """A level that has waited ``wait`` [s] for its flow by ``now`` is used without it."""
        if self.waiting is None or now - self.waiting[1] < wait:
            return PairingResult()
        if not self.overdue:  # once more first: messages already received go first (module docstring)
            self.overdue = True
            return PairingResult()
        y, _ = self.waiting
        self.waiting = None
        return PairingResult(self._update(y))

    def estimate(self) -> StateEstimate:
        """The filters' current estimate, with the flow they were last propagated with."""
        return StateEstimate({m: f.level for m, f in self.filters.items()},
                             {m: f.disturbance for m, f in self.filters.items()}, self.last_flow)

    def _predict(self, flow: float) -> None:
        self.pending_flow = None
        if self.initialised:
            for f in self.filters.values():
                f.propagate(flow)
            self.predicted_samples += 1
        self.last_flow = flow

    def _update(self, y: float) -> StateEstimate:
        flow = self.pending_flow if self.pending_flow is not None else self.last_flow
        self.pending_flow = None
        for f in self.filters.values():
            if self.initialised and flow is not None:
                f.propagate(flow)
            f.correct(y, applied_flow=flow)
        self.initialised = True
        self.last_flow = flow
        self.measurements += 1
        return self.estimate()
