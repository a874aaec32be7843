"""The paper's figure and the metrics table from bags:
``python -m tank_bringup_scripts.report BAG [BAG ...] --png FILE``.

Each bag is one run (lockstep or accelerated) recorded by ``run --bag``; the
controller's mode is read from the bag. A bag whose recorder was killed (no
``metadata.yaml``) is first recovered from its MCAP chunks, and the report says
how many messages were recovered.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tank_bringup_scripts.bag_io import read_closed_loop, recover
from tank_bringup_scripts.cli import configuration_files
from tank_bringup_scripts.metrics import compute_metrics, metrics_table
from tank_bringup_scripts.plotting import plot_results
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters


def readable_bag(bag: Path) -> Path:
    """``bag`` itself, or a recovered copy beside it when its metadata is missing."""
    if (bag / "metadata.yaml").is_file():
        return bag
    mcaps = sorted(bag.glob("*.mcap"))
    if not mcaps:
        raise ValueError(f"{bag}: neither metadata.yaml nor an .mcap file: not a bag")
    target = bag.with_name(bag.name + "_recovered")
    if target.exists():
        print(f"{bag}: no metadata.yaml (recorder killed?); using the copy recovered before: {target}", flush=True)
        return target
    result = recover(mcaps[0], target)
    print(f"{bag}: no metadata.yaml (recorder killed?); recovered {result.messages} messages from "
          f"{result.chunks} complete chunks into {target}", flush=True)
    return target


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="report", description=__doc__.splitlines()[0])
    parser.add_argument("bags", nargs="+", type=Path, metavar="BAG")
    parser.add_argument("--png", type=Path, help="write the figure")
    parser.add_argument("--markdown", type=Path, help="write the metrics table")
    parser.add_argument("--namespace", default="/tank")
    parser.add_argument("--params-file", action="append", default=[], metavar="YAML",
                        help="parameter files the runs used (for the bounds of the constraint check)")
    args = parser.parse_args(argv)
    files = configuration_files(args.params_file)
    params = load_tank_parameters(*files["tank"])
    settings = load_mpc_settings(*files["controller"])
    results, metrics = [], {}
    for bag in args.bags:
        try:
            result = read_closed_loop(readable_bag(bag), args.namespace, params.T_s)
        except (ValueError, OSError) as exc:
            parser.error(str(exc))
        results.append(result)
        name = result.mode if result.mode not in metrics else f"{result.mode} ({bag.name})"
        metrics[name] = compute_metrics(result.t, result.reference, result.level, result.inlet_flow,
                                        result.solve_time, params, settings, result.initial_flow)
    table = metrics_table(metrics)
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n")
    if args.png:
        plot_results(results, params, args.png, title="Conical tank: NMPC vs LMPC (ROS 2 graph, lockstep)")
        print(f"figure: {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
