"""Estimator figures: the filters' update time, and the EKF against the MHE (issue 10).

* :func:`estimator_figures`: one sample's ``correct(y)`` + ``propagate(u)`` of the filter
  of each design model (EKF: nonlinear, KF: linear), fed the measurements and inputs of
  the paper's closed loop of a controller with that design model, several passes from a
  reset filter.
* :func:`estimation_comparison`: the NMPC's closed loop (:func:`run_closed_loop`, as
  ``simulate`` and ``compare --offline`` run it) with ``estimator.method`` ekf and mhe
  on library scenarios. Figures: the RMSE of the level estimate h_hat(t) (the nonlinear
  design model's, corrected with y(t), the one the controller uses) against the true
  level h(t) over the run [m],

      RMSE = sqrt(mean_k (h_hat(t_k) - h(t_k))^2),

  and the estimation time per sample [s]: the run replayed (the plant driven by the
  run's inputs gives the same measurements, checked on the true levels) through a new
  estimator in :class:`~tank_estimator.pairing.SamplePairing`, perf_counter around the
  sample's ``applied_flow`` (propagate) and ``level`` (correct) calls; the replayed
  estimates are checked against the run's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.timing import summary
from tank_bringup_scripts.cli import Configuration
from tank_bringup_scripts.closed_loop import ClosedLoopResult, run_closed_loop
from tank_bringup_scripts.compare import scenario_configuration
from tank_estimator.estimators import ESTIMATOR_METHODS, make_estimators
from tank_estimator.filters import EstimatorTuning, OffsetFreeFilter, make_filter
from tank_estimator.pairing import SamplePairing
from tank_plant.model import TankParameters
from tank_plant.modes import design_model
from tank_plant.process import PlantProcess, ValveSettings, load_valve_settings

#: The name of each design model's filter in the figures.
FILTER_NAMES = {"nonlinear": "ekf", "linear": "kf"}
#: The controller of the comparison (the MHE estimates for the nonlinear design model).
COMPARISON_MODE = "nmpc"
#: The design model whose estimator ``estimator.method`` chooses.
NONLINEAR = "nonlinear"
#: Level noise [m] and seed of the extra case of issue 10: the step down to 0.05 m with 5 mm noise.
BOTTOM_NOISE_STD, BOTTOM_NOISE_SEED = 0.005, 1
#: The MHE's RMSE may exceed the EKF's by this factor there (issue 10: "within 10 %").
MHE_RMSE_FACTOR = 1.1
MM = 1e3


@dataclass(frozen=True)
class Case:
    """A comparison case: library ``scenario`` with optional ``noise_std`` [m] and ``seed``."""

    name: str
    scenario: str
    noise_std: float | None = None
    seed: int | None = None
    description: str = ""


#: The cases: the paper, noise and bottom scenarios, and bottom with 5 mm noise.
CASES = (
    Case("paper", "paper"),
    Case("noise", "noise"),
    Case("bottom", "bottom"),
    Case("bottom_noise", "bottom", BOTTOM_NOISE_STD, BOTTOM_NOISE_SEED,
         "bottom: 1.6 -> 0.1 -> 0.05 m with 5 mm measurement noise (issue 10's case)"),
)


def update_times(estimator: OffsetFreeFilter, result: ClosedLoopResult, runs: int) -> list[float]:
    """Wall time [s] of correct + propagate at every sample of ``result``, ``runs`` passes."""
    times = []
    for _ in range(runs):
        estimator.reset()
        for y, u in zip(result.level, result.inlet_flow):
            y, u = float(y), float(u)
            start = time.perf_counter()
            estimator.correct(y)
            estimator.propagate(u)
            times.append(time.perf_counter() - start)
    return times


def estimator_figures(runs_by_mode: dict[str, ClosedLoopResult], params: TankParameters,
                      tuning: EstimatorTuning, runs: int) -> dict[str, dict[str, Any]]:
    """Update-time summary of the filter of each design model, fed the closed loop of the
    first controller (in ``runs_by_mode``'s order) with that design model."""
    figures: dict[str, dict[str, Any]] = {}
    for mode, result in runs_by_mode.items():
        design = design_model(mode)
        name = f"estimator.{FILTER_NAMES[design]}.update"
        if name in figures:
            continue
        times = update_times(make_filter(design, params, tuning), result, runs)
        figures[name] = summary(times, method="perf_counter around correct(y) + propagate(u)",
                                problems=f"paper closed loop of the {mode.upper()}, {runs} passes")
    return figures


def case_configuration(case: Case, method: str) -> Configuration:
    """The configuration ``simulate --scenario NAME --estimator METHOD`` uses, with the case's noise."""
    config = scenario_configuration(case.scenario, method, [])
    scenario = config.scenario.with_overrides(noise_std=case.noise_std, seed=case.seed)
    return Configuration(config.params, config.settings, config.tuning, scenario, config.plant_params,
                         config.plant_files, config.estimator, config.mhe)


def replay_estimation(config: Configuration, result: ClosedLoopResult) -> dict[str, Any]:
    """The estimation time per sample of ``result``'s run, replayed (module docstring), and
    how far the replay is from the run (true levels and estimates, max abs [m])."""
    valve = load_valve_settings()
    scenario = config.scenario
    plant = PlantProcess(config.plant_params, scenario.initial_level,
                         ValveSettings(scenario.initial_flow, valve.command_timeout, valve.failsafe_flow),
                         disturbance=scenario.total_disturbance, noise_std=scenario.noise_std, seed=scenario.seed)
    estimator = make_estimators(config.params, config.tuning, config.estimator, config.mhe)[NONLINEAR]
    pairing = SamplePairing(config.params, {NONLINEAR: estimator})
    times, levels, estimates = [], [], []
    for k, (t, u) in enumerate(zip(result.t, result.inlet_flow)):
        sample = plant.sample(float(t))
        start = time.perf_counter()
        pairing.applied_flow(sample.applied_flow)
        pairing.level(sample.measured_level)
        times.append(time.perf_counter() - start)
        levels.append(sample.true_level)
        estimates.append(estimator.level)
        plant.command(float(u), float(t))
    out = {"time": times,
           "replay_level_deviation_m": float(np.max(np.abs(np.asarray(levels) - result.level))),
           "replay_estimate_deviation_m": float(np.max(np.abs(np.asarray(estimates) - result.level_estimate)))}
    out["failures"] = int(getattr(estimator, "failures", 0))
    return out


def rmse(result: ClosedLoopResult) -> float:
    """RMSE [m] of the level estimate against the true level over the run."""
    return float(np.sqrt(np.mean((result.level_estimate - result.level) ** 2)))


def estimation_comparison(cases: tuple[Case, ...] = CASES) -> dict[str, dict[str, Any]]:
    """{case: {"description", "samples", method: {...}, "mhe_over_ekf_rmse"}} for every case
    and ``estimator.method`` (module docstring)."""
    out: dict[str, dict[str, Any]] = {}
    for case in cases:
        entry: dict[str, Any] = {}
        for method in ESTIMATOR_METHODS:
            config = case_configuration(case, method)
            result = run_closed_loop(COMPARISON_MODE, config.scenario, config.params, config.settings,
                                     config.tuning, estimator=method, mhe=config.mhe, plant_params=config.plant_params)
            replay = replay_estimation(config, result)
            entry.setdefault("description", case.description or config.scenario.description or case.name)
            entry["samples"] = len(result.t)
            entry[method] = {
                "rmse_mm": rmse(result) * MM,
                "time": summary(replay.pop("time"), method="perf_counter around SamplePairing.applied_flow + "
                                "level (propagate + correct) of the nonlinear design model's estimator",
                                problems=f"{case.name}, {COMPARISON_MODE.upper()} closed loop replayed"),
                "estimator_failures": replay.pop("failures"),
                "controller_failures": int(np.count_nonzero(~result.success)), **replay}
        entry["mhe_over_ekf_rmse"] = entry["mhe"]["rmse_mm"] / entry["ekf"]["rmse_mm"]
        out[case.name] = entry
    return out
