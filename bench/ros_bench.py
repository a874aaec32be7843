"""The ROS 2 part of the benchmark: the graph's wall time in lockstep (each mode, start-up
included, and per sample), the real-time loop's latency and timer jitter, each node's
memory, and a fleet of 100 tanks by the fleet command; their targets (issue 11) for :mod:`bench.report`.

Every measurement starts real node processes in a ROS domain of its own with
localhost-only discovery, and stops them (SIGINT, then SIGKILL).
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from bench.live_bench import markdown_lines as live_lines, run as live_run
from bench.opcua_bench import opcua_loop, target as opcua_target
from bench.ros_support import (
    DOMAIN_BASE, FLEET_RSS_TANKS, LATENCY_SAMPLE_TIME, NODE_MODULES, Observer, distribution, outcome, params_file, ros_env, start_node,
    stop_nodes,
)
from bench.tls_bench import markdown_lines as tls_lines, tls_loop
from tank_bringup_scripts.latency import judge_latencies
from tank_bringup_scripts.scenario import paper_scenario
from tank_plant.model import load_tank_parameters
from tank_plant.modes import MODES

LATENCY_DURATION = 60.0  # s of wall time
#: Wall seconds of steady running of the fleet (the fleet command's window, after its warm-up).
FLEET_DURATION = 100.0
#: s of the paper scenario in the short and the long lockstep run of the per-sample cost
#: (the long one runs on at 0.4 m after the scenario's 400 s: 1000 samples, so that the
#: spread of the start-up, about a second, moves the per-sample cost by about 1 ms at most).
SHORT_DURATION, LONG_DURATION = 20.0, 2000.0
#: Runs of the paper scenario per mode; its wall time is their median (one run's start-up,
#: two thirds of it, spread over 3.1-4.2 s in the same minutes here).
PAPER_RUNS = 3
#: Issue 11's targets: lockstep wall time per mode [s], start-up included, and per sample [s];
#: latency and timer jitter p99 [s]; total RSS of a fleet of FLEET_RSS_TANKS tanks [MB].
LOCKSTEP_WALL_TARGET = 4.0
LOCKSTEP_SAMPLE_TARGET = 5e-3
REALTIME_P99_TARGET = 5e-3
FLEET_RSS_TARGET_MB = 3000.0
#: Issue 22: 1 000 tanks in real time on 2 cores (T_s = 2 s) leave at most about this much CPU
#: per tank-sample [ms] (2 cores * 2 s / 1000 = 4 ms, less the watcher and some headroom).
FLEET_CPU_TARGET_MS = 3.5
#: Tanks and wall seconds of the hop-by-hop cost model (bench.fleet_cost, one process, profiled).
FLEET_COST_TANKS, FLEET_COST_DURATION = 100, 30.0
#: The earlier benchmark's bound of each node's RSS [MB].
NODE_RSS_TARGET_MB = 150.0


def lockstep_wall_time(mode: str, domain: int, duration: float | None = None) -> float:
    """Wall seconds of ``run --clock lockstep`` for the paper scenario (``duration`` [s]
    of it; None: all of it), start-up included."""
    extra = [] if duration is None else ["--duration", f"{duration:g}"]
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "tank_bringup_scripts.run", "--mode", mode, "--clock", "lockstep",
                           "--quiet", "--domain-id", str(domain), *extra], env=ros_env(domain),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.monotonic() - start
    if done.returncode != 0:
        raise RuntimeError(f"run --clock lockstep --mode {mode} {' '.join(extra)} exited {done.returncode}:\n"
                           f"{done.stdout[-3000:]}")
    return wall


def lockstep(mode: str, domain: int) -> dict:
    """The paper scenario in lockstep: its wall time [s], start-up included (the median of
    :data:`PAPER_RUNS` runs, each kept in ``paper_runs_s``), and the cost per sample [s] from
    a long run (:data:`LONG_DURATION` s of the scenario) minus a short one (its first
    :data:`SHORT_DURATION` s), (wall_long - wall_short)/(samples_long - samples_short), so
    that start-up and shut-down cancel."""
    T_s = load_tank_parameters().T_s
    samples = {name: int(round(duration / T_s)) for name, duration in
               (("paper", paper_scenario().duration), ("long", LONG_DURATION), ("short", SHORT_DURATION))}
    paper_runs = [lockstep_wall_time(mode, domain) for _ in range(PAPER_RUNS)]
    wall = {"paper": float(np.median(paper_runs)), "long": lockstep_wall_time(mode, domain, LONG_DURATION),
            "short": lockstep_wall_time(mode, domain, SHORT_DURATION)}
    return {"wall_s": wall["paper"], "paper_runs_s": paper_runs, "samples": samples["paper"], "long_wall_s": wall["long"],
            "long_samples": samples["long"], "short_wall_s": wall["short"], "short_samples": samples["short"],
            "per_sample_s": (wall["long"] - wall["short"]) / (samples["long"] - samples["short"])}


def realtime_loop(domain: int, work: Path) -> dict:
    """The loop's latency, from the plant's publication of a level to the controller's
    publication of the flow it brings about, and each timer's jitter, from the intervals
    between publications: all by the DDS source timestamps, so that the observer's own
    scheduling does not count (the latency at the observer's callbacks is kept beside it).
    And each node's RSS."""
    env = ros_env(domain)
    params = ["--params-file", str(params_file(work, LATENCY_SAMPLE_TIME))]
    observer = Observer(domain, ["/tank"])
    processes = {name: start_node(module, params, env, work / f"{name}.log") for name, module in NODE_MODULES.items()}
    try:
        observer.spin_for(5.0)  # warm-up: discovery, first samples, solver caches
        rss_warm = {n: psutil.Process(p.pid).memory_info().rss for n, p in processes.items()}
        observer.clear()
        observer.spin_for(LATENCY_DURATION)
        window_end = time.time()
        rss_end = {n: psutil.Process(p.pid).memory_info().rss for n, p in processes.items()}
        # the flow of a level that came just before the window's end comes just after it
        observer.spin_for(LATENCY_SAMPLE_TIME)
    finally:
        stop_nodes(list(processes.values()))
        observer.close()
    published, arrivals = observer.published["/tank"], observer.arrivals["/tank"]
    levels = [t for t in published["level"] if t <= window_end]
    deadline = LATENCY_SAMPLE_TIME / 2
    latencies, late = judge_latencies(levels, published["inlet_flow"], deadline, deadline)
    missed = len(late)
    at_observer, _ = judge_latencies([t for t in arrivals["level"] if t <= window_end], arrivals["inlet_flow"],
                                     deadline, deadline)
    flows = [t for t in published["inlet_flow"] if t <= window_end]
    jitter_plant = np.abs(np.diff(levels) - LATENCY_SAMPLE_TIME)
    jitter_controller = np.abs(np.diff(flows) - LATENCY_SAMPLE_TIME)
    return {
        "sample_time_s": LATENCY_SAMPLE_TIME, "samples": len(levels), "missed_deadlines": missed,
        "latency_s": distribution(latencies), "latency_at_observer_s": distribution(at_observer),
        "plant_timer_jitter_s": distribution(jitter_plant), "controller_timer_jitter_s": distribution(jitter_controller),
        "rss_after_warmup_mb": {n: v / 2**20 for n, v in rss_warm.items()},
        "rss_end_mb": {n: v / 2**20 for n, v in rss_end.items()},
    }


def fleet(domain: int, work: Path) -> dict:
    """FLEET_RSS_TANKS tanks with NMPC in real time (T_s = 2 s) by the fleet command
    (``python -m tank_bringup_scripts.fleet``: the nodes of many tanks composed in each
    process, its watcher outside the fleet), FLEET_DURATION s of steady running: its run
    from the JSON it writes (missed samples, latency, CPU per tank-sample, RSS)."""
    report = work / "fleet.json"
    with open(work / "fleet.log", "w") as log:
        subprocess.run([sys.executable, "-m", "tank_bringup_scripts.fleet", "--tanks", str(FLEET_RSS_TANKS),
                        "--mode", "nmpc", "--duration", f"{FLEET_DURATION:g}", "--domain-id", str(domain),
                        "--json", str(report)], env=ros_env(domain), check=True, stdout=log, stderr=log)
    return json.loads(report.read_text())["runs"][0]


def fleet_cost(domain: int, work: Path) -> dict:
    """Where a tank-sample's CPU goes, hop by hop (:mod:`bench.fleet_cost`: FLEET_COST_TANKS
    tanks' nodes in one process, profiled over FLEET_COST_DURATION s)."""
    report = work / "fleet_cost.json"
    with open(work / "fleet_cost.log", "w") as log:
        subprocess.run([sys.executable, "-m", "bench.fleet_cost", "--tanks", str(FLEET_COST_TANKS),
                        "--duration", f"{FLEET_COST_DURATION:g}", "--json", str(report)],
                       env=ros_env(domain), check=True, stdout=log, stderr=log)
    return json.loads(report.read_text())


def run(results: dict) -> None:
    """Measure and store everything under ``results['ros']``: lockstep for each mode of
    ``results['config']['modes']`` (default all of :data:`tank_plant.modes.MODES`)."""
    modes = results.get("config", {}).get("modes", MODES)
    ros: dict = {}
    with tempfile.TemporaryDirectory(prefix="tank_bench_") as tmp:
        work = Path(tmp)
        ros["lockstep"] = {mode: lockstep(mode, DOMAIN_BASE + i) for i, mode in enumerate(modes)}
        domain = DOMAIN_BASE + len(modes)
        ros["realtime"] = realtime_loop(domain, work)
        ros["fleet"] = fleet(domain + 1, work)
        ros["fleet_cost"] = fleet_cost(domain + 2, work)
        ros["opcua"] = opcua_loop(domain + 3, work)
        ros["tls_loop"] = tls_loop(work)
    ros["live"] = live_run()
    results["ros"] = ros


def targets(ros: dict) -> list[dict]:
    """Issue 11's targets for the ROS graph (and the earlier benchmark's node RSS bound), in
    the format of :mod:`bench.report`."""
    if "lockstep" not in ros:
        return []
    out = []
    for mode, ls in ros["lockstep"].items():
        out += [outcome(f"lockstep_wall[{mode}]", f"paper scenario through the ROS graph in lockstep, start-up "
                         f"included (median of {len(ls.get('paper_runs_s', [0]))} runs)", ls["wall_s"], "<=",
                         LOCKSTEP_WALL_TARGET, "s wall", f"lockstep.{mode}.wall_s"),
                outcome(f"lockstep_per_sample[{mode}]", f"lockstep cost per sample: ({LONG_DURATION:g} s run - "
                         f"{SHORT_DURATION:g} s run) / samples between", ls["per_sample_s"], "<=",
                         LOCKSTEP_SAMPLE_TARGET, "s", f"lockstep.{mode}.per_sample_s")]
    rt = ros["realtime"]
    out.append(outcome("latency_p99", f"real time: measurement -> flow latency p99, publication to publication "
                        f"(T_s = {rt['sample_time_s']} s)",
                        rt["latency_s"]["p99"], "<=", REALTIME_P99_TARGET, "s", "realtime.latency_s.p99"))
    for which in ("plant", "controller"):
        out.append(outcome(f"jitter_p99[{which}]", f"real time: {which} timer jitter p99",
                            rt[f"{which}_timer_jitter_s"]["p99"], "<=", REALTIME_P99_TARGET, "s",
                            f"realtime.{which}_timer_jitter_s.p99"))
    for node, rss in rt["rss_end_mb"].items():
        out.append(outcome(f"rss[{node}]", f"RSS of the {node} node after warm-up and {LATENCY_DURATION:.0f} s "
                            "(earlier benchmark's bound)", max(rss, rt["rss_after_warmup_mb"][node]), "<=",
                            NODE_RSS_TARGET_MB, "MB", f"realtime.rss_end_mb.{node}", primary=False))
    fl = ros["fleet"]
    out.append(outcome(f"fleet_missed[{fl['tanks']}]", f"{fl['tanks']} tanks with NMPC in real time (fleet command, "
                        f"{fl['duration_s']:.0f} s): missed samples", fl["missed_samples"], "==", 0, "count",
                        "fleet.missed_samples"))
    out.append(outcome(f"fleet_rss_per_tank[{fl['tanks']}]", f"RSS per tank, {fl['tanks']} tanks "
                        f"(issue 11: {FLEET_RSS_TANKS} tanks in {FLEET_RSS_TARGET_MB / 1e3:g} GB)",
                        fl["rss_per_tank_mb"], "<=", FLEET_RSS_TARGET_MB / FLEET_RSS_TANKS, "MB",
                        "fleet.rss_per_tank_mb"))
    out.append(outcome(f"fleet_cpu_per_tank_sample[{fl['tanks']}]", f"CPU per tank-sample, {fl['tanks']} tanks "
                        "(issue 22: 1 000 tanks on 2 cores)", fl["cpu_per_tank_sample_ms"], "<=", FLEET_CPU_TARGET_MS,
                        "ms", "fleet.cpu_per_tank_sample_ms", primary=False))
    if "opcua" in ros:
        out += opcua_target(ros["opcua"])
    return out


def markdown_lines(ros: dict) -> list[str]:
    """The ROS figures as Markdown (times in ms)."""
    if "lockstep" not in ros:
        return []
    rt = ros["realtime"]

    def dist(d: dict) -> str:
        return f"{d['median'] * 1e3:.2f} / {d['p99'] * 1e3:.2f} / {d['max'] * 1e3:.2f}" if d["n"] else "-"

    lines = ["## ROS 2 graph", "",
             f"Lockstep paper scenario (run script, start-up included; per sample: a {LONG_DURATION:g} s run minus "
             f"a {SHORT_DURATION:g} s run, over the samples between):", "",
             "| mode | paper scenario wall [s]: median (runs) | long run wall [s] | short run wall [s] | per sample [ms] |",
             "|---|---|---|---|---|"]
    lines += [f"| {m} | {ls['wall_s']:.2f} ({', '.join(f'{w:.2f}' for w in ls.get('paper_runs_s', [ls['wall_s']]))}) | "
              f"{ls['long_wall_s']:.2f} | {ls['short_wall_s']:.2f} | {ls['per_sample_s'] * 1e3:.2f} |"
              for m, ls in ros["lockstep"].items()]
    lines += ["",
              f"Real time, T_s = {rt['sample_time_s']} s, {rt['samples']} samples, {rt['missed_deadlines']} missed "
              "(no flow within T_s/2), times median / p99 / max in ms:", "",
              "| figure | median / p99 / max [ms] |", "|---|---|",
              f"| measurement -> flow latency (publication to publication) | {dist(rt['latency_s'])} |",
              f"| the same at the observer's callbacks | {dist(rt['latency_at_observer_s'])} |",
              f"| plant timer jitter (between level publications) | {dist(rt['plant_timer_jitter_s'])} |",
              f"| controller timer jitter (between flow publications) | {dist(rt['controller_timer_jitter_s'])} |", "",
              "| node | RSS after warm-up [MB] | RSS at the end [MB] |", "|---|---|---|"]
    lines += [f"| {n} | {rt['rss_after_warmup_mb'][n]:.1f} | {rt['rss_end_mb'][n]:.1f} |" for n in rt["rss_end_mb"]]
    fl, lat = ros["fleet"], ros["fleet"]["latency_s"]
    latency = f"{lat['p50'] * 1e3:.2f} / {lat['p99'] * 1e3:.2f} / {lat['max'] * 1e3:.2f}" if lat["n"] else "-"
    lines += ["", "Fleet (the fleet command: several tanks' nodes composed per process, each tank its own "
              "namespace, T_s = 2 s, real time):", "",
              "| tanks | processes | start-up [s] | window [s] | samples | missed | latency p50 / p99 / max [ms] "
              "| CPU per tank-sample [ms] | RSS total [MB] | RSS per tank [MB] |", "|---|---|---|---|---|---|---|---|---|---|",
              f"| {fl['tanks']} | {fl['processes']} | {fl['startup_s']:.1f} | {fl['duration_s']:.0f} | {fl['samples']} | "
              f"{fl['missed_samples']} | {latency} | {fl['cpu_per_tank_sample_ms']:.2f} | {fl['rss_total_mb']:.0f} | "
              f"{fl['rss_per_tank_mb']:.1f} |"]
    cost = ros.get("fleet_cost")
    if cost:
        lines += ["", f"Cost per tank-sample, hop by hop ({cost['tanks']} tanks' nodes in one process, "
                  f"{cost['duration_s']:.0f} s, cProfile on the thread's CPU clock; bench/fleet_cost.py):", "",
                  "| hop | CPU per tank-sample [ms] |", "|---|---|"]
        lines += [f"| {hop} | {ms:.3f} |" for hop, ms in cost["hops_ms"].items()]
        lines += [f"| executor + rclpy outside the callbacks | {cost['executor_and_rclpy_ms']:.3f} |",
                  f"| middleware threads | {cost['middleware_threads_ms']:.3f} |",
                  f"| watcher (in the fleet a process of its own) | {cost['watcher_ms']:.3f} |",
                  f"| **process total (profiled)** | **{cost['cpu_per_tank_sample_ms']:.3f}** |"]
    if "live" in ros:
        lines += ["", *live_lines(ros["live"])]
    if "tls_loop" in ros:
        lines += ["", *tls_lines(ros["tls_loop"])]
    return lines + [""]


if __name__ == "__main__":
    out: dict = {}
    run(out)
    print(json.dumps(out, indent=2))
