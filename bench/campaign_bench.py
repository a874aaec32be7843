"""The campaigns' cost (``make bench``; alone: ``python -m bench.campaign_bench [--runs 120]``).

* runs per second of a campaign (NMPC, paper scenario, the robustness spread) with 1 and with
  2 embedded workers, the same runs; the scaling 2 workers / 1 worker (target >= 1.8 on 2 cores);
* one paper-scenario run inside a 1-worker campaign (end to end: its elapsed time / runs) against
  a bare ``run_closed_loop`` of the same inputs in one process (the campaign's first BARE_RUNS
  runs, their mean), solvers built per run as ``simulate`` does (target <= 1.1);
* the machine's own ceiling for that scaling, without Dask: the same bare loop (solvers built
  once) in one process, then in two processes at once; 2 x (time alone) / (time of the slower
  of the two). A campaign cannot scale better than two independent processes do.

Writes ``bench/campaign.json`` and ``bench/campaign.md``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SPEC = """
modes: [nmpc]
runs: {runs}
seed: 5
plant: {{k_v: {{uniform: [-20, 20]}}, R2: {{uniform: [-10, 10]}}}}
noise: {{uniform: [0.0, 0.005]}}
"""
OUT = Path(__file__).resolve().parent
#: The campaign's first runs that are run bare, for the cost of a run without Dask.
BARE_RUNS = 40


def campaign_timing(runs: int, workers: int, root: Path) -> dict:
    """The timing.json of a campaign of ``runs`` NMPC runs on ``workers`` embedded workers."""
    spec = root / f"spec{runs}.yaml"
    spec.write_text(SPEC.format(runs=runs))
    out = root / f"out_{workers}"
    done = subprocess.run([sys.executable, "-m", "tank_bringup_scripts.campaign", str(spec), "--out", str(out),
                           "--workers", str(workers)], capture_output=True, text=True, timeout=3600)
    if done.returncode != 0:
        raise RuntimeError(f"campaign failed: {done.stderr[-2000:]}")
    return json.loads((out / "timing.json").read_text())


def bare_run_seconds(spec: Path, count: int) -> float:
    """Mean wall time [s] of ``run_closed_loop`` over the campaign's first ``count`` runs (the
    same inputs: plant, noise, seed), one after the other in this process, solvers built per
    run as ``simulate`` builds them: the same work as the campaign's runs, without Dask."""
    from tank_bringup_scripts.campaign_runner import closed_loop
    from tank_bringup_scripts.campaign_spec import load_spec

    runs = load_spec(spec).expand()[:count]
    closed_loop(runs[0], reuse_solvers=False)  # the compiled cache warm
    started = time.perf_counter()
    for run in runs:
        closed_loop(run, reuse_solvers=False)
    return (time.perf_counter() - started) / len(runs)


def bare_loop_seconds(repeats: int) -> float:
    """Mean wall time [s] of ``run_closed_loop`` (NMPC, paper), the solvers built once before."""
    from tank_bringup_scripts.campaign_runner import configuration
    from tank_bringup_scripts.closed_loop import run_closed_loop
    from tank_mpc.controllers import make_controllers, wait_compiled

    config = configuration("paper")
    controllers = make_controllers(config.params, config.settings)
    wait_compiled(controllers)
    loop = lambda: run_closed_loop("nmpc", config.scenario, config.params, config.settings,  # noqa: E731
                                   config.tuning, controllers=controllers)
    loop()
    started = time.perf_counter()
    for _ in range(repeats):
        loop()
    return (time.perf_counter() - started) / repeats


def machine_scaling(repeats: int) -> dict:
    """The bare loop in one process, then in two at once (fresh processes, no Dask)."""
    with multiprocessing.get_context("spawn").Pool(2) as pool:
        alone = pool.apply(bare_loop_seconds, (repeats,))
        both = pool.map(bare_loop_seconds, [repeats, repeats], chunksize=1)
    return {"alone_s": alone, "two_at_once_s": both, "scaling": 2 * alone / max(both)}


def measure(runs: int) -> dict:
    with tempfile.TemporaryDirectory() as directory:
        root = Path(directory)
        one, two = campaign_timing(runs, 1, root), campaign_timing(runs, 2, root)
        bare = bare_run_seconds(root / f"spec{runs}.yaml", BARE_RUNS)
    machine = machine_scaling(40)
    per_run = one["elapsed_s"] / one["runs"]
    return {"runs": runs, "one_worker": one, "two_workers": two, "machine": machine,
            "scaling": two["runs_per_s"] / one["runs_per_s"], "bare_run_s": bare,
            "campaign_run_s": per_run, "campaign_over_bare": per_run / bare}


def markdown(result: dict) -> str:
    one, two, machine = result["one_worker"], result["two_workers"], result["machine"]
    rows = [
        ("runs per second, 1 worker", f"{one['runs_per_s']:.2f} (overhead {100 * one['overhead']:.1f} %)", ""),
        ("runs per second, 2 workers", f"{two['runs_per_s']:.2f} (overhead {100 * two['overhead']:.1f} %)", ""),
        ("scaling 2 / 1 workers", f"{result['scaling']:.2f}x", "≥ 1.8x " + ("✔" if result["scaling"] >= 1.8 else "✘")),
        ("the machine's ceiling: the bare loop alone / two processes at once, no Dask",
         f"{1e3 * machine['alone_s']:.0f} / {1e3 * max(machine['two_at_once_s']):.0f} ms a run: "
         f"{machine['scaling']:.2f}x", "(reported)"),
        ("one run in a 1-worker campaign / bare run_closed_loop of the same inputs",
         f"{1e3 * result['campaign_run_s']:.0f} / {1e3 * result['bare_run_s']:.0f} ms = "
         f"{result['campaign_over_bare']:.2f}x", "≤ 1.1x " + ("✔" if result["campaign_over_bare"] <= 1.1 else "✘")),
    ]
    lines = [f"# Campaign benchmark ({result['runs']} NMPC runs of the paper scenario, robustness spread)", "",
             "| figure | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.campaign_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=400, help="runs of each campaign (default 400)")
    parser.add_argument("--out", type=Path, default=OUT, help="directory of campaign.json and campaign.md")
    args = parser.parse_args(argv)
    result = measure(args.runs)
    (args.out / "campaign.json").write_text(json.dumps(result, indent=1) + "\n")
    text = markdown(result)
    (args.out / "campaign.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
