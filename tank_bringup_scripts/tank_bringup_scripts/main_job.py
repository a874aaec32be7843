"""The main job (``make run``): the paper's scenario for both controllers through the
real ROS 2 graph in lockstep, one bag each, the figure and the metrics table, and the
largest difference to the offline closed loop.

Writes into ``results/`` (``--out``): ``bag_nmpc/``, ``bag_lmpc/``, ``paper_nmpc.csv``,
``paper_lmpc.csv``, ``paper.png``, ``metrics.md``.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np

from tank_bringup_scripts import report, run
from tank_bringup_scripts.cli import add_configuration_arguments, load_configuration
from tank_bringup_scripts.closed_loop import ClosedLoopResult, run_closed_loop
from tank_plant.modes import MODES


def without_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option VALUE`` / ``option=VALUE`` (the rest goes on to ``run``)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == option:
            skip = True
        elif not arg.startswith(option + "="):
            out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="main_job", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results"))
    parser.add_argument("--domain-id", type=int)
    add_configuration_arguments(parser)
    args, _ = parser.parse_known_args(argv)
    config = load_configuration(args)
    out = args.out
    for mode in MODES:
        bag = out / f"bag_{mode}"
        if bag.exists():
            shutil.rmtree(bag)
    out.mkdir(parents=True, exist_ok=True)
    passthrough = without_option(argv if argv is not None else sys.argv[1:], "--out")
    for mode in MODES:
        print(f"== {mode.upper()}: paper scenario through the ROS 2 graph (lockstep)", flush=True)
        code = run.main(["--mode", mode, "--clock", "lockstep", "--bag", str(out / f"bag_{mode}"),
                         "--csv", str(out / f"paper_{mode}.csv"), "--quiet", *passthrough])
        if code != 0:
            return code
    print("== metrics (from the bags)", flush=True)
    report.main([str(out / f"bag_{m}") for m in MODES] + ["--png", str(out / "paper.png"),
                                                         "--markdown", str(out / "metrics.md")])
    for mode in MODES:
        ros = ClosedLoopResult.read_csv(out / f"paper_{mode}.csv")
        offline = run_closed_loop(mode, config.scenario, config.params, config.settings, config.tuning)
        n = min(len(ros.t), len(offline.t))
        diff = float(np.max(np.abs(ros.inlet_flow[:n] - offline.inlet_flow[:n])))
        print(f"{mode.upper()}: {n} samples; largest |inlet flow (ROS) - inlet flow (offline)| = {diff:.3e} m^3/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
