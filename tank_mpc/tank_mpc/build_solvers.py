"""``python -m tank_mpc.build_solvers [--params-file YAML ...]``: compile the solvers of the
controllers of every mode into the per-user cache (:mod:`tank_mpc.compiled`), so that the
first run already solves with the compiled functions. ``make setup`` runs it at the
packages' default settings; a parameter file adds its own settings (a changed horizon,
tolerance or iteration limit is another library). Exit status 0 also without a C compiler
(the solvers then run in-process, and it says so)."""
from __future__ import annotations

import argparse
import sys
import time

from tank_mpc.compiled import cache_dir, compiler
from tank_mpc.controllers import make_controllers, wait_compiled
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters
from tank_plant.params import package_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="build_solvers", description=__doc__.splitlines()[0])
    parser.add_argument("--params-file", action="append", default=[], metavar="YAML",
                        help="ROS parameter file(s) over the packages' defaults (tank and controller parameters)")
    parser.add_argument("--solver", default="sqp", help="nmpc.solver (default: sqp)")
    args = parser.parse_args(argv)
    if compiler() is None:
        print("build_solvers: no C compiler (or TANK_MPC_COMPILER=none): the solvers run in-process")
        return 0
    start = time.perf_counter()
    try:
        params = load_tank_parameters(package_config("tank_plant", "tank.yaml"), *args.params_file)
        settings = load_mpc_settings(package_config("tank_mpc", "controller.yaml"), *args.params_file)
        controllers = make_controllers(params, settings, args.solver)
    except ValueError as exc:  # a bad parameter file, named with the parameter
        print(f"build_solvers: {exc}", file=sys.stderr)
        return 2
    in_process = wait_compiled(controllers)
    if in_process:
        print(f"build_solvers: compiling failed for {', '.join(in_process)}: they run in-process", file=sys.stderr)
        return 1
    print(f"build_solvers: the solvers of {', '.join(controllers)} (mpc.horizon = {settings.N}) are compiled "
          f"in {cache_dir()} ({time.perf_counter() - start:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
