"""Estimator update time: one sample's ``correct(y)`` + ``propagate(u)``.

The filters are fed the measurements and inputs of the paper's closed loop of
their controller (EKF: NMPC, KF: LMPC), several passes from a reset filter.
"""
from __future__ import annotations

import time
from typing import Any

from bench.timing import summary
from tank_bringup_scripts.closed_loop import DESIGN_MODEL, ClosedLoopResult
from tank_estimator.filters import EstimatorTuning, OffsetFreeFilter, make_filter
from tank_plant.model import TankParameters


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
    """Update-time summary of the filter of each controller's design model."""
    names = {"nonlinear": "ekf", "linear": "kf"}
    figures = {}
    for mode, result in runs_by_mode.items():
        design = DESIGN_MODEL[mode]
        times = update_times(make_filter(design, params, tuning), result, runs)
        figures[f"estimator.{names[design]}.update"] = summary(
            times, method="perf_counter around correct(y) + propagate(u)",
            problems=f"paper closed loop of the {mode.upper()}, {runs} passes")
    return figures
