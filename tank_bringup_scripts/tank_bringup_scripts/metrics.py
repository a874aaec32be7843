"""Closed-loop figures of merit, from the sampled trajectories.

With the samples t_k = k*T_s, reference r_k, true level h_k and inputs q_k:

* IAE = sum_k |r_k - h_k| * T_s [m s];  ISE = sum_k (r_k - h_k)^2 * T_s [m^2 s]
* overshoot: the largest h_k - r_k after an upward reference step, before the next step [m]
* undershoot: the largest r_k - h_k after a downward step, before the next step [m]
* constraint violations: samples with q_k outside [q_min, q_max], q_k - q_{k-1}
  outside [dq_min, dq_max] (q_{-1} the initial flow), or h_k outside [h_min, h_max],
  each beyond a tolerance of 1e-9
* solve time: median and max [s]
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters

TOLERANCE = 1e-9


@dataclass(frozen=True)
class Metrics:
    iae: float
    ise: float
    overshoot: float
    undershoot: float
    lowest_level_after_step_down: float
    violations: int
    solve_time_median: float
    solve_time_max: float

    ROWS = (
        ("IAE [m s]", "iae", "{:.3f}"),
        ("ISE [m^2 s]", "ise", "{:.3f}"),
        ("largest undershoot after step down [m]", "undershoot", "{:.4f}"),
        ("lowest level after step down [m]", "lowest_level_after_step_down", "{:.4f}"),
        ("overshoot after step up [m]", "overshoot", "{:.4f}"),
        ("constraint violations [samples]", "violations", "{:d}"),
        ("median solve time [ms]", "solve_time_median", "ms"),
        ("max solve time [ms]", "solve_time_max", "ms"),
    )


def step_indices(reference: np.ndarray) -> list[int]:
    return [i for i in range(1, len(reference)) if abs(reference[i] - reference[i - 1]) > TOLERANCE]


def compute_metrics(
    t: np.ndarray, reference: np.ndarray, level: np.ndarray, inlet_flow: np.ndarray, solve_time: np.ndarray,
    params: TankParameters, settings: MPCSettings, initial_flow: float,
) -> Metrics:
    error = reference - level
    iae = float(np.sum(np.abs(error)) * params.T_s)
    ise = float(np.sum(error ** 2) * params.T_s)
    steps = step_indices(reference)
    bounds = steps + [len(reference)]
    overshoot = undershoot = 0.0
    lowest = math.nan
    for i, j in zip(steps, bounds[1:]):
        if reference[i] > reference[i - 1]:
            overshoot = max(overshoot, float(np.max(level[i:j] - reference[i])))
        else:
            undershoot = max(undershoot, float(np.max(reference[i] - level[i:j])))
            lowest = float(np.min(level[i:j]))
    rates = np.diff(np.concatenate(([initial_flow], inlet_flow)))
    bad = ((inlet_flow < params.q_min - TOLERANCE) | (inlet_flow > params.q_max + TOLERANCE)
           | (rates < settings.dq_min - TOLERANCE) | (rates > settings.dq_max + TOLERANCE)
           | (level < settings.h_min - TOLERANCE) | (level > settings.h_max + TOLERANCE)
           | ~np.isfinite(inlet_flow))
    return Metrics(iae, ise, max(overshoot, 0.0), max(undershoot, 0.0), lowest, int(np.sum(bad)),
                   float(np.median(solve_time)), float(np.max(solve_time)))


def metrics_table(named: dict[str, Metrics]) -> str:
    """A Markdown table, one column per controller."""
    names = list(named)
    lines = ["| metric | " + " | ".join(n.upper() for n in names) + " |",
             "|---|" + "---:|" * len(names)]
    for label, attr, fmt in Metrics.ROWS:
        cells = []
        for n in names:
            value = getattr(named[n], attr)
            cells.append(f"{value * 1e3:.3f}" if fmt == "ms" else fmt.format(value))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
