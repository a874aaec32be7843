"""One run of a campaign: the offline closed loop of ``simulate``, and its row of results.

A run is :func:`~tank_bringup_scripts.closed_loop.run_closed_loop` with the scenario's
configuration (as ``simulate --scenario NAME`` loads it), the run's noise, disturbance and noise
seed, its grid point's controller settings, and a plant whose parameters are the nominal ones
times the run's factors. The controllers are built once per process and per (scenario, grid
point) and reset before each run (:class:`~tank_mpc.supervisor.ControllerSupervisor`), so a
worker pays for its solvers once. The row: the run's inputs, then

* ``iae_m_s``, ``ise_m2_s``, ``undershoot_m``, ``overshoot_m``, ``lowest_level_after_step_down_m``,
  ``violations`` (:mod:`tank_bringup_scripts.metrics`);
* ``lowest_level_m`` (the lowest true level of the run), ``input_movement_m3s`` (sum of |q_k - q_{k-1}|),
  ``fallbacks`` (samples not solved to optimality by the active controller);
* ``solve_p50_ms``, ``solve_p95_ms``, ``solve_p99_ms``, ``solve_max_ms``, ``wall_s`` (the loop's time).
"""
from __future__ import annotations

import time
from typing import Any

import numpy as np

from tank_bringup_scripts.campaign_spec import Run, perturbed, settings_with
from tank_bringup_scripts.cli import Configuration, load_configuration
from tank_bringup_scripts.closed_loop import ClosedLoopResult, run_closed_loop
from tank_bringup_scripts.metrics import compute_metrics
from tank_mpc.controllers import make_controllers, wait_compiled

#: Per process: scenario -> its configuration; (scenario, grid point) -> controllers.
_configurations: dict[str, Configuration] = {}
_controllers: dict[tuple, dict] = {}

#: The result columns of a row, after the inputs.
RESULT_COLUMNS = ("iae_m_s", "ise_m2_s", "undershoot_m", "overshoot_m", "lowest_level_after_step_down_m",
                  "violations", "lowest_level_m", "input_movement_m3s", "fallbacks",
                  "solve_p50_ms", "solve_p95_ms", "solve_p99_ms", "solve_max_ms", "wall_s")
#: The columns that depend on the machine's speed, not on the inputs.
TIMING_COLUMNS = ("solve_p50_ms", "solve_p95_ms", "solve_p99_ms", "solve_max_ms", "wall_s")


def configuration(scenario: str) -> Configuration:
    """The configuration ``simulate --scenario scenario`` runs with (cached per process)."""
    if scenario not in _configurations:
        from tank_bringup_scripts.simulate import build_parser
        _configurations[scenario] = load_configuration(build_parser().parse_args(["--scenario", scenario]))
    return _configurations[scenario]


def closed_loop(run: Run, reuse_solvers: bool = True) -> tuple[ClosedLoopResult, Configuration, Any]:
    """The run's closed loop, its configuration and its settings."""
    config = configuration(run.scenario)
    settings = settings_with(config.settings, run.settings)
    key = (run.scenario, run.settings)
    controllers = None
    if reuse_solvers:
        if key not in _controllers:
            _controllers[key] = make_controllers(config.params, settings)
            wait_compiled(_controllers[key])  # every run of the worker with the compiled solvers, from its first sample
        controllers = _controllers[key]
    scenario = config.scenario.with_overrides(noise_std=run.noise_std, seed=run.noise_seed,
                                              disturbance=config.scenario.disturbance + run.disturbance)
    result = run_closed_loop(run.mode, scenario, config.params, settings, config.tuning, estimator=config.estimator,
                             mhe=config.mhe, plant_params=perturbed(config.plant_params, run.factors),
                             controllers=controllers)
    return result, config, settings


def run_row(run: Run) -> dict[str, Any]:
    """The row of ``run`` (see the module docstring)."""
    started = time.perf_counter()
    result, config, settings = closed_loop(run)
    wall = time.perf_counter() - started
    m = compute_metrics(result.t, result.reference, result.level, result.inlet_flow, result.solve_time,
                        config.params, settings, result.initial_flow)
    solve_ms = np.asarray(result.solve_time) * 1e3
    row = run.inputs()
    row.update(iae_m_s=m.iae, ise_m2_s=m.ise, undershoot_m=m.undershoot, overshoot_m=m.overshoot,
               lowest_level_after_step_down_m=m.lowest_level_after_step_down, violations=m.violations,
               lowest_level_m=float(np.min(result.level)),
               input_movement_m3s=float(np.sum(np.abs(np.diff(np.concatenate(([result.initial_flow],
                                                                               result.inlet_flow)))))),
               fallbacks=int(np.sum(~result.success)),
               solve_p50_ms=float(np.percentile(solve_ms, 50)), solve_p95_ms=float(np.percentile(solve_ms, 95)),
               solve_p99_ms=float(np.percentile(solve_ms, 99)), solve_max_ms=float(np.max(solve_ms)), wall_s=wall)
    return row


def run_batch(runs: list[Run]) -> list[dict[str, Any]]:
    """The rows of ``runs``, in order (one task of a campaign)."""
    return [run_row(run) for run in runs]
