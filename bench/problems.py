"""The MPC problems the benchmark solves: one sample's data (x0, u_prev, d, r_0..r_{N-1}).

Two sources:

* :func:`closed_loop_problems`: the sequence a controller meets on the paper's
  scenario (its own closed loop, so replaying it in order on a reset controller
  reproduces the closed loop's warm-start sequence exactly);
* :func:`random_problems`: independent cold states x0 in [0.02, 2] m, u_prev in
  [0, 0.1] m^3/s, d in [-0.04, 0.04] m^3/s, r_k in [0.02, 1.98] m (the NMPC's targets
  are stated for this distribution).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tank_bringup_scripts.closed_loop import ClosedLoopResult, run_closed_loop
from tank_bringup_scripts.scenario import Scenario
from tank_estimator.filters import EstimatorTuning
from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters

#: Random cold states: (low, high) of each datum.
X0_RANGE = (0.02, 2.0)
U_PREV_RANGE = (0.0, 0.1)
D_RANGE = (-0.04, 0.04)
REFERENCE_RANGE = (0.02, 1.98)


@dataclass(frozen=True)
class Problem:
    """One sample: level estimate ``x0`` [m], previous input ``u_prev`` [m^3/s],
    disturbance estimate ``d`` [m^3/s], reference preview ``r`` (N values) [m]."""

    x0: float
    u_prev: float
    d: float
    r: np.ndarray

    def args(self) -> tuple[float, float, float, np.ndarray]:
        """The positional arguments of ``RecedingHorizonController.solve``."""
        return self.x0, self.u_prev, self.d, self.r


def problems_of(result: ClosedLoopResult, scenario: Scenario, params: TankParameters, N: int) -> list[Problem]:
    """The problem of every sample of a closed-loop run."""
    u_prev = np.concatenate(([result.initial_flow], result.inlet_flow[:-1]))
    return [Problem(float(result.level_estimate[k]), float(u_prev[k]), float(result.disturbance_estimate[k]),
                    scenario.reference.preview(float(result.t[k]), N, params.T_s))
            for k in range(len(result.t))]


def closed_loop_problems(mode: str, scenario: Scenario, params: TankParameters, settings: MPCSettings,
                         tuning: EstimatorTuning, nmpc_solver: str = "sqp") -> tuple[list[Problem], ClosedLoopResult]:
    """Run the closed loop of ``mode`` once; return its problem sequence and the run."""
    result = run_closed_loop(mode, scenario, params, settings, tuning, nmpc_solver=nmpc_solver)
    return problems_of(result, scenario, params, settings.N), result


def random_problems(n: int, N: int, seed: int) -> list[Problem]:
    """``n`` independent problems from the random cold-state distribution."""
    rng = np.random.default_rng(seed)
    return [Problem(float(rng.uniform(*X0_RANGE)), float(rng.uniform(*U_PREV_RANGE)),
                    float(rng.uniform(*D_RANGE)), rng.uniform(*REFERENCE_RANGE, size=N))
            for _ in range(n)]
