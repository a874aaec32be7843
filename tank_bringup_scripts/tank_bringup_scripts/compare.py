"""Compare the controllers on every scenario of the library.

``python -m tank_bringup_scripts.compare [--modes nmpc lmpc] [--scenarios paper bottom ...]
[--estimator ekf] [--offline] --out DIR``

Runs each scenario with each mode: by default through the ROS 2 graph in lockstep (``run``,
each run in its own ROS domain, ``--domain-id`` + its index, one bag each under
``DIR/bags/``), with ``--offline`` in the offline closed loop. Shows one progress line,
updated after each run. Writes

* ``DIR/compare.json``: ``{scenario: {mode: {"IAE_m_s", "ISE_m2_s", "undershoot_m",
  "overshoot_m", "violations", "solve_median_ms"}}}`` (the metrics of
  :mod:`tank_bringup_scripts.metrics`, true level against the reference);
* ``DIR/compare.md``: a table per scenario, one column per mode;
* ``DIR/<scenario>.png``: level and inlet flow of every mode.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from tank_bringup_scripts import run
from tank_bringup_scripts.cli import Configuration, add_configuration_arguments, load_configuration
from tank_bringup_scripts.closed_loop import ClosedLoopResult, run_closed_loop
from tank_bringup_scripts.metrics import Metrics, compute_metrics, metrics_table
from tank_bringup_scripts.plotting import plot_results
from tank_bringup_scripts.scenario import scenario_names
from tank_estimator.estimators import ESTIMATOR_METHODS
from tank_plant.modes import MODES

#: The figures of merit in compare.json: key -> (Metrics attribute, factor to the key's unit).
JSON_METRICS = {
    "IAE_m_s": ("iae", 1.0),
    "ISE_m2_s": ("ise", 1.0),
    "undershoot_m": ("undershoot", 1.0),
    "overshoot_m": ("overshoot", 1.0),
    "violations": ("violations", 1),
    "solve_median_ms": ("solve_time_median", 1e3),
}
MAX_DOMAIN_ID = 232
BAR_WIDTH = 30


def metrics_json(metrics: Metrics) -> dict[str, float | int]:
    return {key: getattr(metrics, attr) * factor for key, (attr, factor) in JSON_METRICS.items()}


def estimator_arguments(estimator: str | None) -> list[str]:
    return [] if estimator is None else ["--estimator", estimator]


def scenario_configuration(name: str, estimator: str | None, params_files: list[str]) -> Configuration:
    """The configuration ``simulate --scenario NAME`` and ``run --scenario NAME`` use."""
    parser = argparse.ArgumentParser()
    add_configuration_arguments(parser)
    argv = ["--scenario", name, *estimator_arguments(estimator),
            *(a for f in params_files for a in ("--params-file", f))]
    return load_configuration(parser.parse_args(argv))


class ProgressBar:
    """One line, rewritten after each run: ``[####----]  3/10  noise/lmpc  1m05s``."""

    def __init__(self, total: int, stream: TextIO) -> None:
        self.total, self.stream, self.done = total, stream, 0
        self.t0 = time.monotonic()
        self._width = 0

    def show(self, text: str) -> None:
        filled = BAR_WIDTH * self.done // max(self.total, 1)
        elapsed = int(time.monotonic() - self.t0)
        line = (f"[{'#' * filled}{'-' * (BAR_WIDTH - filled)}] {self.done:>{len(str(self.total))}}/{self.total}"
                f"  {text}  {elapsed // 60}m{elapsed % 60:02d}s")
        self.stream.write("\r" + line.ljust(self._width))
        self._width = len(line)
        self.stream.flush()

    def advance(self, text: str) -> None:
        self.done += 1
        self.show(text)

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()


@dataclass(frozen=True)
class Job:
    scenario: str
    mode: str
    index: int


def run_offline(job: Job, config: Configuration) -> ClosedLoopResult:
    return run_closed_loop(job.mode, config.scenario, config.params, config.settings, config.tuning,
                           estimator=config.estimator, mhe=config.mhe, plant_params=config.plant_params)


def run_ros(job: Job, config: Configuration, args: argparse.Namespace) -> ClosedLoopResult:
    """The job through the ROS 2 graph in lockstep (``run``'s main, its output in the job's log)."""
    from tank_bringup_scripts.bag_io import read_closed_loop

    bag = args.out / "bags" / f"{job.scenario}_{job.mode}"
    if bag.exists():  # a bag of an earlier comparison into the same directory
        shutil.rmtree(bag)
    log = args.out / "logs" / f"{job.scenario}_{job.mode}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    argv = ["--mode", job.mode, "--scenario", job.scenario, *estimator_arguments(args.estimator),
            "--clock", "lockstep", "--bag", str(bag), "--quiet", "--domain-id", str(args.domain_id + job.index),
            *(a for f in args.params_file for a in ("--params-file", f))]
    saved = dict(os.environ)
    try:
        with open(log, "w") as handle, contextlib.redirect_stdout(handle), contextlib.redirect_stderr(handle):
            code = run.main(argv)
    finally:
        os.environ.clear()
        os.environ.update(saved)
    if code != 0:
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-20:])
        raise RunFailed(code, f"run {' '.join(argv)} exited with {code}; {log}:\n{tail}")
    return read_closed_loop(bag, run.build_parser().get_default("namespace"), config.params.T_s)


class RunFailed(RuntimeError):
    def __init__(self, code: int, message: str) -> None:
        super().__init__(message)
        self.code = code


def write_markdown(path: Path, table: dict[str, dict[str, Metrics]], descriptions: dict[str, str],
                   how: str) -> None:
    lines = [f"# Controller comparison ({how})", ""]
    for scenario, metrics in table.items():
        lines += [f"## {descriptions[scenario] or scenario}", "", metrics_table(metrics), ""]
    path.write_text("\n".join(lines))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="compare", description=__doc__.splitlines()[0])
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES), metavar="MODE",
                        help=f"controllers ({', '.join(MODES)}; default: all)")
    names = scenario_names()
    parser.add_argument("--scenarios", "--scenario", nargs="+", choices=names, default=list(names), metavar="NAME",
                        help=f"scenarios of the library ({', '.join(names)}; default: all)")
    parser.add_argument("--estimator", choices=ESTIMATOR_METHODS,
                        help="estimator of the nonlinear design model (default: estimator.method of the estimator's "
                             "parameter files, ekf)")
    parser.add_argument("--offline", action="store_true", help="the offline closed loop instead of the ROS 2 graph")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--params-file", action="append", default=[], metavar="YAML",
                        help="extra ROS parameter file(s) for every run (as simulate and run take them)")
    parser.add_argument("--domain-id", type=int,
                        help="ROS domain of the first run, the next runs the following ones (default: the "
                             f"environment's ROS_DOMAIN_ID, else {run.DEFAULT_DOMAIN_ID})")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    modes, scenarios = list(dict.fromkeys(args.modes)), list(dict.fromkeys(args.scenarios))
    jobs = [Job(s, m, i) for i, (s, m) in enumerate((s, m) for s in scenarios for m in modes)]
    if args.domain_id is None:
        args.domain_id = int(os.environ.get("ROS_DOMAIN_ID", run.DEFAULT_DOMAIN_ID))
    if not args.offline and not 0 <= args.domain_id <= MAX_DOMAIN_ID - len(jobs) + 1:
        parser.error(f"--domain-id: the {len(jobs)} runs need ROS domains {args.domain_id}.."
                     f"{args.domain_id + len(jobs) - 1}, beyond 0..{MAX_DOMAIN_ID}")
    try:
        configs = {s: scenario_configuration(s, args.estimator, args.params_file) for s in scenarios}
    except ValueError as exc:
        parser.error(str(exc))
    args.out.mkdir(parents=True, exist_ok=True)
    how = "offline closed loop" if args.offline else "ROS 2 graph, lockstep"
    how += ", estimator " + ", ".join(sorted({c.estimator for c in configs.values()}))
    bar = ProgressBar(len(jobs), sys.stderr)
    results: dict[str, dict[str, ClosedLoopResult]] = {s: {} for s in scenarios}
    table: dict[str, dict[str, Metrics]] = {s: {} for s in scenarios}
    try:
        for job in jobs:
            bar.show(f"{job.scenario}/{job.mode} ...")
            config = configs[job.scenario]
            result = run_offline(job, config) if args.offline else run_ros(job, config, args)
            results[job.scenario][job.mode] = result
            table[job.scenario][job.mode] = compute_metrics(
                result.t, result.reference, result.level, result.inlet_flow, result.solve_time, config.params,
                config.settings, result.initial_flow)
            bar.advance(f"{job.scenario}/{job.mode} IAE {table[job.scenario][job.mode].iae:.2f} m s")
    except RunFailed as exc:
        bar.close()
        print(f"compare failed: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        bar.close()
        print("compare stopped", file=sys.stderr)
        return 130
    bar.close()
    document = {s: {m: metrics_json(table[s][m]) for m in modes} for s in scenarios}
    (args.out / "compare.json").write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
    write_markdown(args.out / "compare.md", table, {s: configs[s].scenario.description for s in scenarios}, how)
    for s in scenarios:
        title = f"{configs[s].scenario.description or s} ({how})"
        plot_results([results[s][m] for m in modes], configs[s].params, args.out / f"{s}.png", title=title)
    figures = ", ".join(f"{s}.png" for s in scenarios)
    print(f"wrote {args.out}/: compare.json, compare.md, {figures}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
