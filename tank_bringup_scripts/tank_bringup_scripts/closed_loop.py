"""The offline closed loop: plant, estimator and controller sample by sample, no ROS.

At each sample k (t = k*T_s): measure y(t); correct the filter of the
controller's design model with y(t); solve the MPC with (h_hat, d_hat), the
previous input and the reference preview r(t + j*T_s); apply u(t) to the plant
from t to t + T_s; propagate the filter with u(t).
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field

import numpy as np

from tank_bringup_scripts.scenario import Scenario
from tank_estimator.filters import EstimatorTuning, make_filter
from tank_mpc.base import RecedingHorizonController
from tank_mpc.lmpc import LMPC
from tank_mpc.ltv import LTVMPC
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters
from tank_plant.simulator import TankSimulator

MODES = ("nmpc", "lmpc")
#: The design model of each controller, and so which filter it uses.
DESIGN_MODEL = {"nmpc": "nonlinear", "lmpc": "linear", "ltv": "nonlinear"}
CSV_COLUMNS = ("t_s", "reference_m", "level_m", "level_estimate_m", "disturbance_estimate_m3s",
               "inlet_flow_m3s", "solve_time_s")


def make_controller(mode: str, params: TankParameters, settings: MPCSettings, nmpc_solver: str = "sqp") -> RecedingHorizonController:
    if mode == "nmpc":
        return NMPC(params, settings, solver=nmpc_solver)
    if mode == "lmpc":
        return LMPC(params, settings)
    if mode == "ltv":
        return LTVMPC(params, settings)
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


@dataclass
class ClosedLoopResult:
    """One row per sample k: t = k*T_s; ``level`` is the true level at t and
    ``inlet_flow`` the flow applied from t to t + T_s."""

    mode: str
    t: np.ndarray
    reference: np.ndarray
    level: np.ndarray
    level_estimate: np.ndarray
    disturbance_estimate: np.ndarray
    inlet_flow: np.ndarray
    solve_time: np.ndarray
    success: np.ndarray = field(default_factory=lambda: np.array([], dtype=bool))
    status: list[str] = field(default_factory=list)
    initial_flow: float = math.nan

    def columns(self) -> tuple[np.ndarray, ...]:
        return (self.t, self.reference, self.level, self.level_estimate, self.disturbance_estimate,
                self.inlet_flow, self.solve_time)

    def write_csv(self, path: str | os.PathLike[str]) -> None:
        with open(path, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(CSV_COLUMNS)
            for row in zip(*self.columns()):
                writer.writerow([repr(float(v)) for v in row])

    @classmethod
    def read_csv(cls, path: str | os.PathLike[str], mode: str = "") -> "ClosedLoopResult":
        with open(path, newline="") as handle:
            reader = csv.reader(handle)
            header = tuple(next(reader))
            if header != CSV_COLUMNS:
                raise ValueError(f"{path}: expected columns {','.join(CSV_COLUMNS)}, got {','.join(header)}")
            data = np.array([[float(v) for v in row] for row in reader]).reshape(-1, len(CSV_COLUMNS))
        return cls(mode, *data.T)


def run_closed_loop(
    mode: str,
    scenario: Scenario,
    params: TankParameters,
    settings: MPCSettings,
    tuning: EstimatorTuning,
    nmpc_solver: str = "sqp",
) -> ClosedLoopResult:
    """Run ``scenario`` with the controller ``mode`` ("nmpc" or "lmpc")."""
    controller = make_controller(mode, params, settings, nmpc_solver)
    estimator = make_filter(DESIGN_MODEL[mode], params, tuning)
    plant = TankSimulator(params, scenario.initial_level, disturbance=scenario.disturbance_at,
                          noise_std=scenario.noise_std, seed=scenario.seed)
    n = scenario.samples(params)
    rows = {name: np.empty(n) for name in ("t", "r", "h", "h_hat", "d_hat", "u", "solve")}
    success, status = np.empty(n, dtype=bool), []
    u_prev = scenario.flow0(params)
    for k in range(n):
        t = k * params.T_s
        y = plant.measure()
        estimator.correct(y)
        solution = controller.solve(estimator.level, u_prev, estimator.disturbance,
                                    scenario.reference.preview(t, settings.N, params.T_s))
        rows["t"][k], rows["r"][k], rows["h"][k] = t, scenario.reference.value(t), plant.h
        rows["h_hat"][k], rows["d_hat"][k] = estimator.level, estimator.disturbance
        rows["u"][k], rows["solve"][k] = solution.u, solution.solve_time
        success[k] = solution.success
        status.append(solution.status)
        plant.step(solution.u, params.T_s)
        estimator.propagate(solution.u)
        u_prev = solution.u
    return ClosedLoopResult(mode, rows["t"], rows["r"], rows["h"], rows["h_hat"], rows["d_hat"], rows["u"],
                            rows["solve"], success, status, initial_flow=scenario.flow0(params))
