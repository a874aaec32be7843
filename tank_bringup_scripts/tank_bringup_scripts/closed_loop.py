"""The offline closed loop: plant, estimator and controller sample by sample, no ROS.

The very policies the nodes run, in the order the lockstep protocol runs them. At each
sample k (t_k = k*T_s):

1. the plant (:class:`PlantProcess`: tank and valve) reports the flow applied over
   [t_{k-1}, t_k) and the measured level y_k;
2. the estimator's :class:`SamplePairing` propagates both filters with that flow and
   corrects them with y_k (the first measurement starts them);
3. the :class:`ControllerSupervisor` solves the active mode's controller with its design
   model's estimate (fallbacks and safe input included) and the reference preview, or
   applies the operator's flow in manual (the scenario's operator actions at their samples);
4. the valve applies the input from t_k.
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field

import numpy as np

from tank_bringup_scripts.scenario import Scenario
from tank_estimator.estimators import make_estimators
from tank_estimator.filters import EstimatorTuning
from tank_estimator.mhe import MHESettings
from tank_estimator.pairing import SamplePairing
from tank_mpc.base import RecedingHorizonController
from tank_mpc.settings import MPCSettings
from tank_mpc.supervisor import ControllerSupervisor
from tank_plant.model import TankParameters
from tank_plant.modes import MODES
from tank_plant.process import PlantProcess, ValveSettings, load_valve_settings

CSV_COLUMNS = ("t_s", "reference_m", "level_m", "level_estimate_m", "disturbance_estimate_m3s",
               "inlet_flow_m3s", "solve_time_s")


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
    valve: ValveSettings | None = None,
    estimator: str = "ekf",
    mhe: MHESettings | None = None,
    plant_params: TankParameters | None = None,
    controllers: dict[str, RecedingHorizonController] | None = None,
) -> ClosedLoopResult:
    """Run ``scenario`` with the controller ``mode`` (one of :data:`tank_plant.modes.MODES`);
    ``valve`` defaults to the plant's config/plant.yaml, its initial flow to the scenario's;
    ``estimator`` (ekf | mhe) estimates for the nonlinear design model. The controller and
    the estimators use the design model ``params``; the plant is simulated with
    ``plant_params`` (default: ``params``; other values: plant-model mismatch). ``controllers``:
    prebuilt ones for ``params`` and ``settings`` (reset first; see :class:`ControllerSupervisor`)."""
    plant_params = params if plant_params is None else plant_params
    if plant_params.T_s != params.T_s:
        raise ValueError(f"the plant's sample time must be the design model's ({params.T_s} s), got {plant_params.T_s}")
    valve = load_valve_settings() if valve is None else valve
    valve = ValveSettings(scenario.initial_flow, valve.command_timeout, valve.failsafe_flow)
    plant = PlantProcess(plant_params, scenario.initial_level, valve, disturbance=scenario.total_disturbance,
                         noise_std=scenario.noise_std, seed=scenario.seed)
    pairing = SamplePairing(params, make_estimators(params, tuning, estimator, mhe))
    supervisor = ControllerSupervisor(params, settings, mode, nmpc_solver, schedule=scenario.operator,
                                      controllers=controllers)
    supervisor.set_reference(scenario.reference)
    n = scenario.samples(params)
    rows = {name: np.empty(n) for name in ("t", "r", "h", "h_hat", "d_hat", "u", "solve")}
    success, status = np.empty(n, dtype=bool), []
    initial_flow = plant.flow
    for k in range(n):
        t = k * params.T_s
        sample = plant.sample(t)
        pairing.applied_flow(sample.applied_flow)
        estimate = pairing.level(sample.measured_level).estimate
        decision = supervisor.step(t, estimate)
        plant.command(decision.u, t)
        rows["t"][k], rows["r"][k], rows["h"][k] = t, scenario.reference.value(t), sample.true_level
        rows["h_hat"][k], rows["d_hat"][k] = decision.level_estimate, decision.disturbance_estimate
        rows["u"][k], rows["solve"][k] = decision.u, decision.solution.solve_time
        success[k] = decision.solution.success
        status.append(decision.solution.status)
    return ClosedLoopResult(mode, rows["t"], rows["r"], rows["h"], rows["h_hat"], rows["d_hat"], rows["u"],
                            rows["solve"], success, status, initial_flow=initial_flow)
