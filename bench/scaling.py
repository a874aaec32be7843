"""Solve time against the horizon N: the paper's closed loop run at each N.

Times are the ``solve_time`` field of each sample's
:class:`~tank_mpc.settings.MPCSolution` (the solver call alone) over the
closed-loop run, a warm-started sequence (the scenario may be cut short). The
NMPC is built and its compiled solver cached before each run; ``sqp`` beyond
:data:`tank_mpc.nmpc.SQP_MAX_HORIZON` is served by fatrop (``served_by``). The
growth exponent is the
least-squares slope of log(median time) against log(N).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.timing import summary
from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.scenario import Scenario
from tank_estimator.filters import EstimatorTuning
from tank_mpc.nmpc import NMPC, SOLVERS
from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters
from tank_plant.modes import MODES

#: NMPC solvers that are references, not candidates for the controller.
REFERENCE_SOLVERS = ("ipopt",)


def growth_exponent(horizons: Sequence[int], times: Sequence[float]) -> float:
    """Slope of log(time) against log(N) (1 = linear, 3 = cubic)."""
    slope, _ = np.polyfit(np.log(np.asarray(horizons, dtype=float)), np.log(np.asarray(times, dtype=float)), 1)
    return float(slope)


def local_exponents(horizons: Sequence[int], times: Sequence[float]) -> list[float]:
    """The slope between consecutive horizons."""
    return [math.log(t1 / t0) / math.log(n1 / n0)
            for n0, n1, t0, t1 in zip(horizons, horizons[1:], times, times[1:])]


def variants(modes: Sequence[str] = MODES) -> list[tuple[str, str, str]]:
    """(name, closed-loop mode, NMPC solver) of every controller to scale: each NMPC solver
    of :data:`tank_mpc.nmpc.SOLVERS` that is not a reference, and the other modes."""
    out = [(f"nmpc.{solver}", "nmpc", solver) for solver in SOLVERS if solver not in REFERENCE_SOLVERS] + \
        [(mode, mode, "sqp") for mode in MODES if mode != "nmpc"]
    return [variant for variant in out if variant[1] in modes]


def scale(mode: str, solver: str, horizons: Sequence[int], scenario: Scenario, params: TankParameters,
          settings: MPCSettings, tuning: EstimatorTuning) -> dict[str, Any]:
    """Per-N time summaries of one controller and its growth exponents."""
    per_n = {}
    for N in horizons:
        served = {}
        if mode == "nmpc":  # build (and compile) before the run is timed; note what serves N
            nmpc = NMPC(params, settings.replace(N=N), solver=solver)
            nmpc.wait_compiled()
            served = {"served_by": nmpc.solver_name, "compiled": nmpc.compiled}
        result = run_closed_loop(mode, scenario, params, settings.replace(N=N), tuning, nmpc_solver=solver)
        per_n[str(N)] = summary(result.solve_time, failures=int(np.count_nonzero(~result.success)), **served)
    medians = [per_n[str(N)]["median"] for N in horizons]
    return {"horizons": list(horizons), "per_N": per_n, "growth_exponent": growth_exponent(horizons, medians),
            "local_exponents": local_exponents(horizons, medians),
            "method": "MPCSolution.solve_time (solver call only), closed loop, warm sequence",
            "problems": f"paper scenario, first {scenario.duration:g} s ({scenario.samples(params)} samples) per N"}


def scaling_figures(horizons: Sequence[int], scenario: Scenario, params: TankParameters, settings: MPCSettings,
                    tuning: EstimatorTuning, modes: Sequence[str] = MODES) -> dict[str, dict[str, Any]]:
    """:func:`scale` for every :func:`variants` entry of ``modes``."""
    return {name: scale(mode, solver, horizons, scenario, params, settings, tuning)
            for name, mode, solver in variants(modes)}
