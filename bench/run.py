"""``make bench``: run the offline benchmark, then the ROS part if there is one.

    python -m bench.run [--runs 6] [--random 1000] [--seed 1] [--horizons 10,20,50,100]
                        [--scaling-duration 200] [--nmpc-solver sqp] [--out bench] [--skip-ros]
                        [--modes nmpc,lmpc,ltv] [--steps controllers,accuracy,dompc,estimators,scaling]

``--modes nmpc --steps controllers,accuracy,dompc,scaling --skip-ros`` measures the
NMPC alone; the default modes are all of :data:`tank_plant.modes.MODES`. The estimator
step times the filters on the closed loops of the controllers step and compares the
EKF with the MHE on the paper, noise and bottom scenarios (:mod:`bench.estimators`).

Writes ``results.json`` (every figure in seconds with median, p99, max, its
target and pass flag, machine information) and ``results.md`` (printed too).

ROS hook: if the module :mod:`bench.ros_bench` exists, ``bench.ros_bench.run(results)``
is called after the offline part, with the results dict (which it may read and
extend; a dict it returns is stored as ``results['ros']``); otherwise the ROS
section is recorded as "not measured" (``--skip-ros``: "skipped"). Figures it
adds to ``results['figures']`` (same format: unit "s", n, median, p99, max)
appear in the Markdown table too.
Nothing is installed here: ``make bench`` installs requirements-bench.txt.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from typing import Any

from bench.offline import STEPS, Context
from bench.report import attach_targets, machine_info, markdown, write_json
from tank_bringup_scripts.scenario import paper_scenario
from tank_estimator.filters import load_estimator_tuning
from tank_mpc.nmpc import SOLVERS
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters
from tank_plant.modes import MODES

ROS_MODULE = "bench.ros_bench"
#: The names of the offline steps (``measure_<name>`` in :data:`bench.offline.STEPS`).
STEP_NAMES = tuple(step.__name__.removeprefix("measure_") for step in STEPS)
DEFAULT_OUT = os.path.dirname(os.path.abspath(__file__))


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m bench.run", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=6, help="passes over the paper closed loop (default 6)")
    parser.add_argument("--random", type=int, default=1000, help="random states (default 1000)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the random states (default 1)")
    parser.add_argument("--horizons", default="10,20,50,100", help="horizons of the scaling study")
    parser.add_argument("--scaling-duration", type=float, default=200.0,
                        help="seconds of the paper scenario run at each horizon (default 200: the step up)")
    parser.add_argument("--out", default=DEFAULT_OUT, help="directory of results.json and results.md")
    parser.add_argument("--nmpc-solver", default="sqp", choices=[s for s in SOLVERS if s != "ipopt"],
                        help="NMPC solver of the main figures (default sqp; the scaling study runs every one)")
    parser.add_argument("--skip-ros", action="store_true", help="do not run the ROS part (bench/ros_bench.py)")
    parser.add_argument("--modes", default=",".join(MODES), help=f"controllers to measure (default {','.join(MODES)})")
    parser.add_argument("--steps", default=",".join(STEP_NAMES),
                        help=f"offline steps to run, in their order (default {','.join(STEP_NAMES)})")
    args = parser.parse_args(argv)
    modes, steps = args.modes.split(","), args.steps.split(",")
    if not modes or any(m not in MODES for m in modes):
        parser.error(f"--modes takes a subset of {','.join(MODES)}, got {args.modes!r}")
    if not steps or any(step not in STEP_NAMES for step in steps):
        parser.error(f"--steps takes a subset of {','.join(STEP_NAMES)}, got {args.steps!r}")
    args.modes, args.steps = tuple(modes), tuple(steps)
    return args


def new_results(args: argparse.Namespace) -> dict[str, Any]:
    return {"schema": 1, "machine": machine_info(),
            "config": {"runs": args.runs, "random_states": args.random, "seed": args.seed,
                       "nmpc_solver": args.nmpc_solver, "modes": list(args.modes), "steps": list(args.steps),
                       "horizons": [int(n) for n in args.horizons.split(",")],
                       "scaling_duration_s": args.scaling_duration},
            "figures": {}, "accuracy": {}, "ratios": {}, "ltv_over_lmpc": {}, "estimation": {}, "scaling": {},
            "targets": []}


@contextlib.contextmanager
def solver_stdout_captured(results: dict[str, Any]) -> Iterator[None]:
    """Keep what the solvers' C code prints on stdout (qpOASES's licence banner and
    its "ERROR: Maximum number of working set recalculations" messages, printed
    whatever its printLevel) out of the report; count it in ``results['solver_stdout']``."""
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+") as capture:
        os.dup2(capture.fileno(), 1)
        try:
            yield
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
            capture.seek(0)
            lines = [line.strip() for line in capture if line.strip()]
    errors = [line for line in lines if "ERROR" in line]
    results["solver_stdout"] = {"lines": len(lines), "qpoases_error_lines": len(errors),
                                "distinct_errors": sorted({line.lstrip("-> ") for line in errors})}


def run_offline(args: argparse.Namespace, results: dict[str, Any]) -> None:
    """Every step of :data:`bench.offline.STEPS`, timed, with the defaults of the stack."""
    ctx = Context(params=load_tank_parameters(), settings=load_mpc_settings(), tuning=load_estimator_tuning(),
                  scenario=paper_scenario(), runs=args.runs, n_random=args.random, seed=args.seed,
                  horizons=results["config"]["horizons"], scaling_duration=args.scaling_duration,
                  results=results, nmpc_solver=args.nmpc_solver, modes=args.modes)
    results["config"].update(N=ctx.settings.N, settings=ctx.settings.to_mapping())
    results["step_seconds"] = {}
    for step in STEPS:
        if step.__name__.removeprefix("measure_") not in args.steps:
            continue
        start = time.perf_counter()
        step(ctx)
        results["step_seconds"][step.__name__] = time.perf_counter() - start
        print(f"bench: {step.__name__} done in {results['step_seconds'][step.__name__]:.1f} s", file=sys.stderr)


def run_ros_part(results: dict[str, Any]) -> bool:
    """The hook: ``bench.ros_bench.run(results)`` if that module exists. False if it raised
    (the error is recorded, the offline results are still written)."""
    if importlib.util.find_spec(ROS_MODULE) is None:
        results["ros"] = {"status": "not measured"}
        return True
    try:
        section = importlib.import_module(ROS_MODULE).run(results)
    except Exception as exc:  # noqa: BLE001 - reported, and the exit code says so
        results["ros"] = {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
        return False
    if isinstance(section, dict):
        results["ros"] = section
    results.setdefault("ros", {"status": "measured"})
    return True


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    results = new_results(args)
    with solver_stdout_captured(results):
        run_offline(args, results)
    results["offline_elapsed_s"] = time.perf_counter() - start
    results["machine"]["loadavg_after_offline"] = list(os.getloadavg())
    ros_ok = True
    if args.skip_ros:
        results["ros"] = {"status": "skipped"}
    else:
        ros_ok = run_ros_part(results)
    results["elapsed_s"] = time.perf_counter() - start
    attach_targets(results)
    os.makedirs(args.out, exist_ok=True)
    write_json(results, os.path.join(args.out, "results.json"))
    text = markdown(results)
    with open(os.path.join(args.out, "results.md"), "w") as handle:
        handle.write(text)
    print(text)
    return 0 if ros_ok else 1


if __name__ == "__main__":
    sys.exit(main())
