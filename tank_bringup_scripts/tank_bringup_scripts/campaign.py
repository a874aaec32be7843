"""Monte-Carlo and tuning campaigns on Dask: ``python -m tank_bringup_scripts.campaign SPEC.yaml --out DIR``.

Every run of the campaign file (:mod:`tank_bringup_scripts.campaign_spec`) is the offline
closed loop of ``simulate`` (:mod:`tank_bringup_scripts.campaign_runner`), executed on
``dask.distributed``: by default an embedded ``LocalCluster`` with one single-threaded worker
process per core, with ``--scheduler tcp://HOST:8786`` an existing cluster (``dask scheduler``
and ``dask worker`` on other machines, each with this project installed). Runs go out in
batches (one task each), so the per-task overhead stays small against the runs; each worker
builds its solvers once. Results: ``DIR/runs.parquet`` (a row per run), ``DIR/summary.md`` and
figures (:mod:`tank_bringup_scripts.campaign_results`). Ctrl-C stops cleanly and keeps every
finished batch; ``--resume`` runs what is missing, no run twice.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

from tank_bringup_scripts.campaign_results import SUMMARY, TIMING, CampaignDirectory, draw_figures, summary_markdown
from tank_bringup_scripts.campaign_runner import run_batch
from tank_bringup_scripts.campaign_spec import CampaignError, Run, load_spec

#: A task holds at most this many runs, and at least one; by default the runs to do are cut into
#: about BATCHES_PER_WORKER tasks per worker (a killed campaign loses at most its running tasks).
#: At the end one worker may still run its last task while the others have none left: with 8
#: tasks per worker (25 runs, 3.5 s) that idle tail took 2-8 % of 2 workers' time in 400 runs;
#: a task costs Dask a few ms, a run 0.13 s.
MAX_BATCH, BATCHES_PER_WORKER = 25, 32
#: Longest wait [s] for a scheduler to answer, and for its first worker.
CONNECT_TIMEOUT = 10.0


def batches(runs: list[Run], size: int) -> list[list[Run]]:
    return [runs[i:i + size] for i in range(0, len(runs), size)]


def default_batch_size(todo: int, workers: int) -> int:
    return max(1, min(MAX_BATCH, math.ceil(todo / (BATCHES_PER_WORKER * max(workers, 1)))))


def connect(scheduler: str | None, workers: int):
    """(client, cluster or None): the scheduler at ``scheduler``, else a LocalCluster of
    ``workers`` single-threaded worker processes. CampaignError if the scheduler cannot be
    reached or has no worker."""
    from dask.distributed import Client, LocalCluster

    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
        return Client(cluster), cluster
    try:
        client = Client(scheduler, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise CampaignError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
    try:
        client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
    except TimeoutError:
        client.close()
        raise CampaignError(f"the Dask scheduler {scheduler} has no worker (waited {CONNECT_TIMEOUT:g} s)") from None
    return client, None


def execute(client, todo: list[Run], directory: CampaignDirectory, batch_size: int, total: int, done: int) -> int:
    """Run ``todo`` in batches on ``client``, writing each finished batch; the runs done."""
    from dask.distributed import as_completed
    from tqdm import tqdm

    futures = client.map(run_batch, batches(todo, batch_size), pure=False)
    with tqdm(total=total, initial=done, unit="run", file=sys.stderr, mininterval=1.0, smoothing=0.1,
              dynamic_ncols=True) as progress:
        try:
            for future in as_completed(futures):
                rows = future.result()
                directory.write_part(rows)
                done += len(rows)
                progress.update(len(rows))
        finally:
            client.cancel(futures)
    return done


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="campaign", description=__doc__.splitlines()[0])
    parser.add_argument("spec", metavar="SPEC.yaml", help="the campaign file")
    parser.add_argument("--out", required=True, metavar="DIR", help="results directory")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                        help="worker processes of the embedded cluster (default: one per core)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask scheduler instead")
    parser.add_argument("--resume", action="store_true", help="continue the campaign in DIR")
    parser.add_argument("--batch-size", type=int, metavar="RUNS", help="runs per task (default: see the code)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.workers < 1 or (args.batch_size is not None and args.batch_size < 1):
        parser.error("--workers and --batch-size must be >= 1")
    try:
        spec = load_spec(args.spec)
        runs = spec.expand()
    except CampaignError as exc:
        parser.error(str(exc))
    directory = CampaignDirectory(args.out, spec.digest(), len(runs))
    if args.resume:
        try:
            directory.check_resumable()
        except ValueError as exc:
            parser.error(str(exc))
    elif directory.holds_campaign():
        parser.error(f"{args.out} holds a campaign already: --resume continues it, or choose another --out")
    try:
        client, cluster = connect(args.scheduler, args.workers)
    except CampaignError as exc:
        parser.error(str(exc))
    if not args.resume:
        directory.create(Path(args.spec).read_text())
    done = directory.done()
    todo = [run for run in runs if run.index not in done]
    workers = len(client.scheduler_info()["workers"])
    size = args.batch_size or default_batch_size(len(todo), workers)
    print(f"campaign: {len(runs)} runs ({len(done)} done, {len(todo)} to do) on {workers} workers, "
          f"{size} runs per task", file=sys.stderr)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops as Ctrl-C does
    started = time.monotonic()
    count = len(done)
    try:
        count = execute(client, todo, directory, size, len(runs), len(done))
        # a cluster's workers may join after the first one (--scheduler waits for one): the
        # throughput is per worker that was there at the end
        workers = max(workers, len(client.scheduler_info()["workers"]))
    except KeyboardInterrupt:
        count = len(directory.done())
        print(f"campaign: interrupted; {count} of {len(runs)} runs kept in {args.out} (--resume continues)",
              file=sys.stderr)
        return 130
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    elapsed = time.monotonic() - started
    table = directory.assemble()
    rows = table.to_pylist()
    (directory.root / SUMMARY).write_text(summary_markdown(rows, f"Campaign {Path(args.spec).name}"))
    figures = draw_figures(rows, directory.root)
    timing = throughput([r["wall_s"] for r in rows if r["run"] not in done], elapsed, workers)
    (directory.root / TIMING).write_text(json.dumps(timing, indent=1) + "\n")
    print(f"campaign: {timing['runs']} runs in {elapsed:.1f} s ({timing['runs_per_s']:.2f} runs/s, "
          f"{100 * timing['overhead']:.1f} % of the workers' time outside the runs); "
          f"{directory.root / 'runs.parquet'}, {directory.root / SUMMARY}, "
          f"{', '.join(str(f) for f in figures)}", file=sys.stderr)
    return 0


def throughput(run_walls: list[float], elapsed: float, workers: int) -> dict:
    """Runs per second, and the overhead: the share of the workers' time (workers x elapsed) not
    spent inside a run's closed loop (task dispatch, serialization, solver builds, idle at the end)."""
    busy = float(sum(run_walls))
    return {"runs": len(run_walls), "elapsed_s": elapsed, "workers": workers,
            "runs_per_s": len(run_walls) / elapsed if elapsed > 0 else 0.0,
            "run_wall_median_s": sorted(run_walls)[len(run_walls) // 2] if run_walls else 0.0,
            "overhead": 1.0 - busy / (workers * elapsed) if elapsed > 0 else 0.0}


if __name__ == "__main__":
    sys.exit(main())
