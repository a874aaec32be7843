"""What NMPC and LMPC share: input checks, the safe result of a failed solve."""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from tank_mpc.settings import MPCSettings, MPCSolution, check_inputs, safe_input
from tank_plant.model import TankParameters


class RecedingHorizonController(ABC):
    """Base of both controllers. ``solve(x0, u_prev, d, reference)`` -> :class:`MPCSolution`.

    ``x0`` level estimate [m], ``u_prev`` input applied over the last sample
    [m^3/s], ``d`` disturbance estimate [m^3/s], ``reference`` the preview
    r_0..r_{N-1} [m] (or one value for all). A failed solve (solver status not
    optimal, or a non-finite solution) never propagates: the previous plan shifted
    by one sample is applied, else ``u_prev`` is held, clipped into the input and
    rate bounds, and the solution says so (``success`` False, ``status``).
    """

    name = ""

    def __init__(self, params: TankParameters, settings: MPCSettings) -> None:
        settings.check_against(params)
        self.params, self.settings, self.N = params, settings, settings.N
        self._last_plan: np.ndarray | None = None

    def solve(self, x0: float, u_prev: float, d: float, reference: Any) -> MPCSolution:
        x0, u_prev, d, r = check_inputs(x0, u_prev, d, reference, self.params, self.N)
        solution = self._solve(x0, u_prev, d, r)
        if solution is None or not solution.success:
            return self._fallback(x0, u_prev, d, solution)
        self._last_plan = solution.inputs
        return solution

    @property
    def plan(self) -> np.ndarray | None:
        """The inputs u_0..u_{N-1} [m^3/s] of the last sample's plan (solved or shifted), or None."""
        return self._last_plan

    def continue_plan(self, plan: np.ndarray | None) -> None:
        """Take over ``plan``, the plan of a controller that this one replaces (new settings,
        same horizon), as the previous plan of its fallback."""
        if plan is not None and plan.shape == (self.N,):
            self._last_plan = np.array(plan, dtype=float)

    def wait_compiled(self, timeout: float | None = None) -> bool:
        """Wait (at most ``timeout`` s) until every function of this controller that can be
        compiled (:mod:`tank_mpc.compiled`) runs compiled: True then, False if one runs
        in-process (no compiler, or still compiling at the timeout). None here."""
        return True

    def reset(self) -> None:
        """Forget the warm start and the previous plan."""
        self._last_plan = None
        self._reset_solver()

    def _result(self, inputs: np.ndarray, levels: np.ndarray, u_prev: float, **info: Any) -> MPCSolution:
        return MPCSolution(u=safe_input(float(inputs[0]), u_prev, self.params, self.settings),
                           inputs=inputs, levels=levels, **info)

    def _fallback(self, x0: float, u_prev: float, d: float, failed: MPCSolution | None) -> MPCSolution:
        if self._last_plan is not None and self._last_plan.size > 1:
            plan = np.append(self._last_plan[1:], self._last_plan[-1])
            status = "fallback: shifted previous plan"
            self._last_plan = plan
        else:  # no plan to shift: hold, and keep having none (a held input is no plan of this controller's)
            plan = np.full(self.N, u_prev)
            status = "fallback: hold previous input"
            self._last_plan = None
        self._reset_solver()
        plan = np.array([safe_input(float(u), u_prev, self.params, self.settings) if k == 0 else float(u)
                         for k, u in enumerate(plan)])
        return self._result(
            plan, self.predict(x0, plan, d), u_prev, success=False, status=status,
            solver_status=failed.solver_status if failed else "exception",
            iterations=failed.iterations if failed else 0, cost=math.nan,
            solve_time=failed.solve_time if failed else 0.0,
        )

    @abstractmethod
    def predict(self, x0: float, inputs: np.ndarray, d: float) -> np.ndarray:
        """Levels x_0..x_N [m] of the design model under ``inputs``."""

    @abstractmethod
    def _solve(self, x0: float, u_prev: float, d: float, r: np.ndarray) -> MPCSolution | None:
        """Solve one sample with checked data; None or success False on failure."""

    @abstractmethod
    def _reset_solver(self) -> None:
        """Drop the warm start."""
