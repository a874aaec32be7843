"""Offline closed loop (no ROS): ``python -m tank_bringup_scripts.simulate --mode nmpc --csv out.csv``.

Writes one CSV row per sample (columns ``t_s,reference_m,level_m,level_estimate_m,
disturbance_estimate_m3s,inlet_flow_m3s,solve_time_s``), optionally the paper's
figure (``--png``), and prints the metrics.
"""
from __future__ import annotations

import argparse
import sys

from tank_bringup_scripts.cli import add_configuration_arguments, parse_configuration
from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_plant.modes import MODES
from tank_bringup_scripts.metrics import compute_metrics, metrics_table
from tank_bringup_scripts.plotting import plot_results
from tank_mpc.nmpc import SOLVERS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="simulate", description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=MODES, default="nmpc", help="controller")
    parser.add_argument("--csv", metavar="FILE", help="write the closed-loop trajectory")
    parser.add_argument("--png", metavar="FILE", help="draw the paper's figure")
    parser.add_argument("--nmpc-solver", choices=SOLVERS, default="sqp",
                        help="sqp (SQP + qpOASES; N <= 20), fatrop (long horizons), ipopt")
    add_configuration_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, config = parse_configuration(parser, argv)
    result = run_closed_loop(args.mode, config.scenario, config.params, config.settings, config.tuning,
                             nmpc_solver=args.nmpc_solver, estimator=config.estimator, mhe=config.mhe,
                             plant_params=config.plant_params)
    if args.csv:
        result.write_csv(args.csv)
    if args.png:
        plot_results([result], config.params, args.png, title=f"{args.mode.upper()}, scenario {args.scenario}")
    metrics = compute_metrics(result.t, result.reference, result.level, result.inlet_flow, result.solve_time,
                              config.params, config.settings, result.initial_flow)
    print(metrics_table({args.mode: metrics}))
    failures = int((~result.success).sum())
    if failures:
        print(f"{failures} samples used a fallback input", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
