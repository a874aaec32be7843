"""The offline measurements: controllers, solution quality, do-mpc, estimators, scaling.

Problem sets (N from the controller settings; the NMPC's compiled solver is built
and cached before anything is timed):

* ``closed_loop``: the paper's closed loop of the controller, replayed ``runs``
  times in order, each pass on a newly built controller (warm-started sequence;
  the first pass reproduces the closed loop's inputs, checked);
* ``random_cold``: ``n_random`` random states, ``reset()`` before each solve;
* ``random_warm``: the same states solved in order without reset.

Every mode of :data:`tank_plant.modes.MODES` by default (nmpc, lmpc, ltv); the LTV's
median times are also stated as ratios to the LMPC's (``results['ltv_over_lmpc']``),
and the NMPC's IPOPT rescues (a solve the SQP could not finish from any start) are
counted per problem set (``ipopt_rescues`` of its ``.wall`` figures). The LTV solves an
approximation of the NMPC's problem, so it has no reference in the accuracy step.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable

import numpy as np

from bench.dompc_reference import DoMpcNMPC
from bench.estimators import estimation_comparison, estimator_figures
from bench.problems import Problem, closed_loop_problems, random_problems
from bench.reference import deviation, lmpc_reference, nmpc_reference, reference_record
from bench.scaling import scaling_figures
from bench.timing import SolveRecord, median_ratios, repeat_sequence, solve_sequence, stdout_lines, summary
from tank_bringup_scripts.closed_loop import ClosedLoopResult
from tank_bringup_scripts.scenario import Scenario
from tank_estimator.filters import EstimatorTuning
from tank_mpc.controllers import make_controller
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters
from tank_plant.modes import MODES

WALL = "perf_counter around controller.solve()"
SOLVER = "MPCSolution.solve_time (solver call only)"
REFERENCES: dict[str, Callable[[TankParameters, MPCSettings], Any]] = {"nmpc": nmpc_reference, "lmpc": lmpc_reference}
REFERENCE_NAMES = {"nmpc": "IPOPT tol 1e-12", "lmpc": "same QP in qpOASES (exact active set)"}


@dataclass
class Context:
    """What every measurement needs; ``problems`` and ``records`` fill up as it goes
    (problems[mode][set], records[mode][set], closed_loop[mode])."""

    params: TankParameters
    settings: MPCSettings
    tuning: EstimatorTuning
    scenario: Scenario
    runs: int
    n_random: int
    seed: int
    horizons: list[int]
    scaling_duration: float
    results: dict[str, Any]
    nmpc_solver: str = "sqp"
    modes: tuple[str, ...] = MODES
    problems: dict[str, dict[str, list[Problem]]] = field(default_factory=dict)
    records: dict[str, dict[str, SolveRecord]] = field(default_factory=dict)
    closed_loop: dict[str, ClosedLoopResult] = field(default_factory=dict)

    def figure(self, name: str, samples: Any, **meta: Any) -> None:
        self.results["figures"][name] = summary(samples, **meta)


def _describe(problem_set: str, ctx: Context) -> str:
    if problem_set == "closed_loop":
        return f"paper closed loop, {ctx.runs} passes x {ctx.scenario.samples(ctx.params)} samples, warm"
    order = "reset before each" if problem_set.endswith("cold") else "warm sequence"
    return f"{ctx.n_random} random states (seed {ctx.seed}), {order}"


def _record_figures(ctx: Context, mode: str, problem_set: str, record: SolveRecord) -> None:
    problems = _describe(problem_set, ctx)
    rescues = {"ipopt_rescues": record.rescues} if mode == "nmpc" else {}
    ctx.figure(f"{mode}.{problem_set}.wall", record.wall, method=WALL, problems=problems, failures=record.failures,
               **rescues)
    ctx.figure(f"{mode}.{problem_set}.solver", record.solver, method=SOLVER, problems=problems)


def compiled_nmpc(params: TankParameters, settings: MPCSettings, solver: str) -> dict[str, Any]:
    """Build the NMPC once and wait until its compiled solver is in the cache, so that
    the controllers built for the measurements load it at once; what serves it."""
    start = time.perf_counter()
    nmpc = NMPC(params, settings, solver=solver)
    nmpc.wait_compiled()
    return {"solver": nmpc.solver_name, "compiled": nmpc.compiled, "note": nmpc.solver_note,
            "max_iterations": nmpc.max_iterations, "build_and_compile_s": time.perf_counter() - start}


def measure_controllers(ctx: Context) -> None:
    """Solve time of the controllers on every problem set; the NMPC's stdout is counted."""
    random_set = random_problems(ctx.n_random, ctx.settings.N, ctx.seed)
    if "nmpc" in ctx.modes:
        ctx.results["nmpc_build"] = compiled_nmpc(ctx.params, ctx.settings, ctx.nmpc_solver)
    for mode in ctx.modes:
        problems, result = closed_loop_problems(mode, ctx.scenario, ctx.params, ctx.settings, ctx.tuning,
                                                ctx.nmpc_solver)
        ctx.closed_loop[mode] = result
        ctx.problems[mode] = {"closed_loop": problems, "random_cold": random_set, "random_warm": random_set}
        build = partial(make_controller, mode, ctx.params, ctx.settings, ctx.nmpc_solver)
        with stdout_lines() as printed:
            controller = build()
            records = {"closed_loop": repeat_sequence(build, problems, ctx.runs),
                       "random_cold": solve_sequence(controller, random_set, cold=True),
                       "random_warm": solve_sequence(controller, random_set, cold=False)}
        ctx.results.setdefault("solve_stdout", {})[mode] = {
            "lines": len(printed), "qpoases_lines": sum("qpOASES" in line for line in printed),
            "first_lines": printed[:5]}
        ctx.records[mode] = records
        for problem_set, record in records.items():
            _record_figures(ctx, mode, problem_set, record)
        replay = np.abs(np.asarray(records["closed_loop"].u0[:len(problems)]) - result.inlet_flow).max()
        ctx.results["figures"][f"{mode}.closed_loop.wall"]["replay_max_deviation_m3s"] = float(replay)
    if {"ltv", "lmpc"} <= set(ctx.modes):
        ctx.results["ltv_over_lmpc"] = {problem_set: median_ratios(ctx.records["ltv"][problem_set],
                                                                   ctx.records["lmpc"][problem_set])
                                        for problem_set in ctx.records["ltv"]}


def measure_accuracy(ctx: Context) -> None:
    """First moves of the controllers against their tightly converged references."""
    for mode in (m for m in ctx.modes if m in REFERENCES):  # the LTV solves an approximation: no reference
        reference = REFERENCES[mode](ctx.params, ctx.settings)
        by_problems: dict[int, SolveRecord] = {}
        for problem_set, problems in ctx.problems[mode].items():
            key = id(problems)
            if key not in by_problems:
                by_problems[key] = reference_record(reference, problems)
            ctx.results["accuracy"][f"{mode}.{problem_set}"] = {
                "reference": REFERENCE_NAMES[mode], **deviation(ctx.records[mode][problem_set], by_problems[key])}


def _dompc_record(dompc: DoMpcNMPC, problems: list[Problem], passes: int, cold: bool) -> dict[str, list]:
    out: dict[str, list] = {"wall": [], "solver": [], "u0": [], "success": []}
    for _ in range(passes):
        dompc.reset()
        for problem in problems:
            if cold:
                dompc.reset()
            step = dompc.solve(problem)
            for name in out:
                out[name].append(getattr(step, name))
    return out


def measure_dompc(ctx: Context) -> None:
    """do-mpc on the NMPC's closed-loop (warm, its own warm start) and random-cold
    problems; median time ratios to ours and the largest first-move difference."""
    if "nmpc" not in ctx.modes:
        return
    dompc = DoMpcNMPC(ctx.params, ctx.settings)
    sets = {"closed_loop": (ctx.runs, False), "random_cold": (1, True)}
    for problem_set, (passes, cold) in sets.items():
        ours = ctx.records["nmpc"][problem_set]
        theirs = _dompc_record(dompc, ctx.problems["nmpc"][problem_set], passes, cold)
        problems = _describe(problem_set, ctx)
        failures = len(theirs["success"]) - sum(theirs["success"])
        ctx.figure(f"dompc.{problem_set}.wall", theirs["wall"], method="perf_counter around mpc.make_step()",
                   problems=problems, failures=failures)
        ctx.figure(f"dompc.{problem_set}.solver", theirs["solver"], method="IPOPT t_wall_total (record_time)",
                   problems=problems)
        diff = np.abs(np.asarray(theirs["u0"]) - np.asarray(ours.u0))
        no_slack = diff[~np.asarray(ours.slack)]
        ctx.results["ratios"][f"dompc_over_nmpc.{problem_set}"] = {
            "wall_median_ratio": float(np.median(theirs["wall"]) / np.median(ours.wall)),
            "solver_median_ratio": float(np.median(theirs["solver"]) / np.median(ours.solver)),
            "max_abs_u0_difference": float(diff.max()),
            "max_abs_u0_difference_no_slack": float(no_slack.max()) if no_slack.size else None,
            "problems_with_slack": int(diff.size - no_slack.size), "n": int(diff.size), "dompc_failures": failures,
            "level_bounds": "soft: set_nl_cons(soft_constraint=True, penalty_term_cons=rho_1) on x_{k+1}",
        }


def measure_estimators(ctx: Context) -> None:
    """The filters' update times on the closed loops measured (step ``controllers``), and
    the EKF against the MHE on the library scenarios (:mod:`bench.estimators`)."""
    ctx.results["figures"].update(estimator_figures(ctx.closed_loop, ctx.params, ctx.tuning, ctx.runs))
    ctx.results["estimation"] = estimation_comparison()


def measure_scaling(ctx: Context) -> None:
    scenario = ctx.scenario.with_overrides(duration=min(ctx.scaling_duration, ctx.scenario.duration))
    ctx.results["scaling"] = scaling_figures(ctx.horizons, scenario, ctx.params, ctx.settings, ctx.tuning,
                                             ctx.modes)


#: The offline steps in order (each a function of the context).
STEPS: tuple[Callable[[Context], None], ...] = (
    measure_controllers, measure_accuracy, measure_dompc, measure_estimators, measure_scaling)
