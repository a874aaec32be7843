r"""The controller's policy each sample, without rclpy: the node and the offline loop
run this same code.

Per sample t, with the latest state estimate (its age [s]) and the reference profile:

1. u_{-1}: the flow applied over the past sample as the estimate reports it, unless the
   estimate's measurement came before the last published input (a lagging estimate, e.g. an
   estimator working through a backlog: its applied flow is older than that input, and a
   step from it could break the rate limit against what the valve has now); else the last
   published input; else the steady-state flow of the estimated level.
2. No estimate, or one older than ``estimate_timeout``: the **safe input**: move,
   rate-limited, towards the open-loop flow that holds the reference, k_v*sqrt(r_0) - d_hat
   (hold the input without a reference), from the last published input. Severity ERROR.
3. No reference: hold u_{-1} (rate-limited, bounded). Severity WARN.
4. Else solve the active controller of ``mode`` with its design model's estimate and the
   preview r_k = r(t + k*T_s). The **fallback chain** when it fails: its own shifted previous
   plan (base class), its remaining N - 1 moves; then the other modes' controllers
   (each with its own design model's estimate); then hold u_{-1}. Severity OK when the first solve succeeded, else WARN.

A mode switch is bumpless: the new controller starts cold from the applied input under
the same rate limit. In ``manual`` (the operator's AUTO/MAN) nothing is solved: the input moves,
rate-limited and bounded, from u_{-1} towards ``manual_flow``; on entering manual without a
flow of its own the operator's flow is u_{-1} (the input holds: AUTO -> MAN starts from the
applied flow), and MAN -> AUTO is the bumpless switch above. Scheduled operator actions
(:mod:`tank_mpc.operator`) apply at the first sample at or after their time.
References outside the level bounds are clipped into them (WARN).
Every returned input is finite and within the input and rate bounds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tank_mpc.base import RecedingHorizonController
from tank_mpc.controllers import make_controllers
from tank_mpc.operator import TIME_TOLERANCE, OperatorAction
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import MPCSettings, MPCSolution, safe_input
from tank_plant.estimate import StateEstimate
from tank_plant.model import TankParameters, steady_state_flow
from tank_plant.modes import CONTROLLER_MODES, MANUAL, MODES, design_model

OK, WARN, ERROR = "ok", "warn", "error"


@dataclass(frozen=True)
class Decision:
    """The outcome of one sample: ``u`` [m^3/s] to apply, the ``u_prev`` it was bounded
    against, the controller's ``solution`` (``status`` says which path), a ``severity``
    (ok | warn | error), and what it was computed from: the design model's estimate
    (NaN without one) and the reference r_0 (NaN without one); ``mode_event``: the switch a
    scheduled operator action made at this sample ('' if none)."""

    u: float
    u_prev: float
    solution: MPCSolution
    severity: str
    level_estimate: float
    disturbance_estimate: float
    reference: float
    mode_event: str = ""


class ControllerSupervisor:
    """See the module docstring. ``mode`` one of :data:`tank_plant.modes.CONTROLLER_MODES`;
    ``schedule``: operator actions in time order."""

    def __init__(self, params: TankParameters, settings: MPCSettings, mode: str = "nmpc",
                 nmpc_solver: str = "sqp", estimate_timeout: float = math.inf,
                 schedule: tuple[OperatorAction, ...] = (),
                 controllers: dict[str, RecedingHorizonController] | None = None) -> None:
        """``controllers``: one per mode, built for ``params`` and ``settings`` (solvers reused
        across runs, e.g. by a campaign's worker); each is reset, so the supervisor starts as
        with new ones. Default: built here."""
        _check_mode(mode)
        self.params, self.settings, self.nmpc_solver = params, settings, nmpc_solver
        if controllers is None:
            controllers = make_controllers(params, settings, nmpc_solver)
        else:
            for controller in controllers.values():
                if controller.params != params or controller.settings != settings:
                    raise ValueError("the controllers given were built for other parameters or settings")
                controller.reset()
        self.controllers: dict[str, RecedingHorizonController] = controllers
        self.mode = mode
        #: The automatic mode in force or, in manual, the one before it (its design model's estimate is reported).
        self.auto_mode = mode if mode != MANUAL else MODES[0]
        #: The operator's flow in manual [m^3/s]; None: u_{-1} at the next sample (the input holds).
        self.manual_flow: float | None = None
        self.schedule = list(schedule)
        self.estimate_timeout = estimate_timeout
        self.reference: ReferenceProfile | None = None
        self.last_flow: float | None = None  # the last input returned [m^3/s] ...
        self.last_flow_time = -math.inf  # ... and the time of its sample [s]
        self.consecutive_failures = 0
        self.fallbacks = 0
        self.samples = 0

    # -- configuration ----------------------------------------------------------------
    def configure(self, settings: MPCSettings) -> None:
        """New settings: the controllers rebuilt (ValueError/RuntimeError leaves all as it was),
        each continuing the plan of the one it replaces (for its fallback) if N is unchanged."""
        settings.check_against(self.params)
        if settings != self.settings:
            controllers = make_controllers(self.params, settings, self.nmpc_solver)
            for mode, controller in controllers.items():
                controller.continue_plan(self.controllers[mode].plan)
            self.settings, self.controllers = settings, controllers

    def switch(self, mode: str) -> str:
        """Switch to ``mode`` at the next sample; returns the event text ('' if no change).
        Into manual the operator's flow is reset to u_{-1} (see :meth:`set_manual_flow`)."""
        _check_mode(mode)
        if mode == self.mode:
            return ""
        old, self.mode = self.mode, mode
        if mode == MANUAL:
            self.manual_flow = None
        else:
            self.auto_mode = mode
            self.controllers[mode].reset()
        self.consecutive_failures = 0
        return f"switched {old} -> {mode}"

    def resume(self) -> None:
        """Commanding starts again after a pause (the controller node's lifecycle: activate
        after deactivate): the next sample starts from the applied flow the estimate reports,
        not from the last input returned before the pause (the valve may have moved since, e.g.
        to its fail-safe flow), and each controller cold, as after a mode switch (no shifted
        plan of before the pause as its fallback)."""
        self.last_flow, self.last_flow_time = None, -math.inf
        for controller in self.controllers.values():
            controller.reset()
        self.consecutive_failures = 0

    def set_manual_flow(self, flow: float) -> None:
        """The operator's flow [m^3/s] for manual: finite and within [q_min, q_max], else ValueError."""
        p = self.params
        if not (isinstance(flow, (int, float)) and math.isfinite(flow) and p.q_min <= flow <= p.q_max):
            raise ValueError(f"manual_flow must be a finite number in [{p.q_min}, {p.q_max}] m^3/s, got {flow!r}")
        self.manual_flow = float(flow)

    def _apply_schedule(self, t: float) -> str:
        """The operator actions due at ``t``; the text of the switches they made."""
        events = []
        while self.schedule and self.schedule[0].t <= t + TIME_TOLERANCE:
            action = self.schedule.pop(0)
            events.append(self.switch(action.mode))
            if action.mode == MANUAL:
                self.set_manual_flow(action.manual_flow)
        return "; ".join(e for e in events if e)

    def set_reference(self, profile: ReferenceProfile) -> str:
        """Use ``profile`` from now on, clipped into the level bounds; returns a warning
        text if it had to be clipped, else ''."""
        s = self.settings
        if all(s.h_min <= v <= s.h_max for v in profile.levels):
            self.reference = profile
            return ""
        self.reference = profile.clipped(s.h_min, s.h_max)
        return f"reference received, clipped into the level bounds [{s.h_min}, {s.h_max}] m"

    # -- the sample -------------------------------------------------------------------
    def step(self, t: float, estimate: StateEstimate | None, age: float = 0.0,
             measured_at: float | None = None) -> Decision:
        """The input of the sample at time ``t`` [s] (see the module docstring); ``age`` [s]
        of ``estimate``, ``measured_at`` [s, the clock of ``t``] the time of the measurement it
        was corrected with (None: not known, taken as current)."""
        mode_event = self._apply_schedule(t)
        model = design_model(self.auto_mode)
        u_prev = self._previous_input(estimate, model, measured_at)
        r = None if self.reference is None else self.reference.preview(t, self.settings.N, self.params.T_s)
        stale = estimate is None or age > self.estimate_timeout
        if stale and self.last_flow is not None:  # a stale estimate's applied flow is as old as it
            u_prev = self.last_flow
        if self.mode == MANUAL:
            solution = self._manual_solution(u_prev, "estimate stale" if stale else "")
            severity = WARN if stale else OK
        elif stale:
            why = "estimate stale" if estimate is not None else "no estimate"
            solution, severity = self._safe_solution(u_prev, r, estimate, model, why), ERROR
        elif r is None:
            solution, severity = self._safe_solution(u_prev, None, estimate, model, "no reference: holding the input"), WARN
        else:
            solution = self._solve(estimate, u_prev, r)
            severity = OK if solution.success else WARN
        u = solution.u
        if not math.isfinite(u):  # cannot happen (every path is bounded); never return it
            u = safe_input(u_prev, u_prev, self.params, self.settings)
        self.last_flow, self.last_flow_time = u, t
        self.samples += 1
        return Decision(u, u_prev, solution, severity,
                        estimate.level[model] if estimate is not None else math.nan,
                        estimate.disturbance[model] if estimate is not None else math.nan,
                        float(r[0]) if r is not None else math.nan, mode_event)

    def _previous_input(self, estimate: StateEstimate | None, model: str, measured_at: float | None) -> float:
        if estimate is not None and estimate.applied_flow is not None:
            lagging = measured_at is not None and self.last_flow is not None and measured_at <= self.last_flow_time
            if not lagging:
                return estimate.applied_flow
        if self.last_flow is not None:
            return self.last_flow
        level = estimate.level[model] if estimate is not None else self.params.h_L
        return float(steady_state_flow(level, self.params))

    def _solve(self, estimate: StateEstimate, u_prev: float, r: np.ndarray) -> MPCSolution:
        def solve(mode: str) -> MPCSolution:
            model = design_model(mode)
            return self.controllers[mode].solve(estimate.level[model], u_prev, estimate.disturbance[model], r)

        solution = solve(self.mode)
        if solution.success:
            self.consecutive_failures = 0
            return solution
        self.fallbacks += 1
        self.consecutive_failures += 1
        if solution.status.startswith("fallback: shifted") and self.consecutive_failures < self.settings.N:
            return solution
        for other_mode in (m for m in MODES if m != self.mode):  # each with its own design model's estimate
            candidate = solve(other_mode)
            if candidate.success:
                return MPCSolution(u=candidate.u, success=False, status=f"fallback: {other_mode}",
                                   solver_status=candidate.solver_status, iterations=candidate.iterations,
                                   cost=candidate.cost, solve_time=solution.solve_time + candidate.solve_time,
                                   levels=candidate.levels, inputs=candidate.inputs)
        u = safe_input(u_prev, u_prev, self.params, self.settings)
        return MPCSolution(u=u, success=False, status="fallback: hold previous input",
                           solver_status=solution.solver_status, iterations=solution.iterations, cost=math.nan,
                           solve_time=solution.solve_time, levels=solution.levels, inputs=solution.inputs)

    def _manual_solution(self, u_prev: float, note: str) -> MPCSolution:
        if self.manual_flow is None:
            self.manual_flow = min(max(u_prev, self.params.q_min), self.params.q_max)
        u = safe_input(self.manual_flow, u_prev, self.params, self.settings)
        return MPCSolution(u=u, success=True, status="manual" + (f" ({note})" if note else ""),
                           solver_status="not solved", iterations=0, cost=math.nan, solve_time=0.0,
                           levels=np.array([]), inputs=np.array([]))

    def _safe_solution(self, u_prev: float, r: np.ndarray | None, estimate: StateEstimate | None, model: str,
                       why: str) -> MPCSolution:
        target = u_prev
        if r is not None and estimate is not None:
            target = float(steady_state_flow(max(float(r[0]), 0.0), self.params)) - estimate.disturbance[model]
        u = safe_input(target, u_prev, self.params, self.settings)
        return MPCSolution(u=u, success=False, status=f"safe input: {why}", solver_status="not solved", iterations=0,
                           cost=math.nan, solve_time=0.0, levels=np.array([]), inputs=np.array([]))


def _check_mode(mode: str) -> None:
    if mode not in CONTROLLER_MODES:
        raise ValueError(f"mode must be one of {', '.join(CONTROLLER_MODES)}, got {mode!r}")
