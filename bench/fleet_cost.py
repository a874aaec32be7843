"""Where a fleet tank-sample's CPU time goes, hop by hop: ``python -m bench.fleet_cost --tanks K``.

One process runs the nodes of K tanks as one child of the ``fleet`` command does
(:func:`tank_bringup_scripts.fleet.node_factories`, rclpy's EventsExecutor, real time,
T_s of tank.yaml), plus, unless ``--no-watcher``, the fleet's watcher in a context of its
own (in the fleet it is a process of its own; here its cost is timed apart). After
``--warmup`` s, over ``--duration`` s, it measures the process's CPU time (all threads) and
the main thread's, and attributes the main thread's CPU to the hops by cProfile with the
thread's CPU clock as its timer (the cumulative CPU of the callbacks that make each hop).
The executor's own part (taking messages, timers, rclpy's calls into the middleware) is the
main thread's CPU outside every Python callback; the middleware's threads (Fast DDS's
receive and event threads) are the rest of the process's CPU. cProfile adds about a
microsecond per Python call, so the Python hops read somewhat high: ``--no-profile`` gives
the process's CPU unprofiled. Costs are ms of CPU per tank-sample (K * duration / T_s
samples). Keep runs short on a shared machine (``flock /tmp/tank_heavy.lock``).
"""
from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import sys
import time
from functools import partial
from pathlib import Path

#: (hop, functions by (file suffix, name) whose cumulative CPU it is, functions whose cumulative
#: CPU is taken off it). The hops are disjoint parts of the nodes' callbacks.
PLANT_SAMPLE = ("tank_plant/plant_node.py", "_publish_sample")
PLANT_STATUS = ("tank_plant/plant_node.py", "_publish_diagnostics")
PLANT_COMMAND = ("tank_plant/plant_node.py", "_on_command")
INTEGRATION = ("tank_plant/simulator.py", "step")
PROCESS_SAMPLE = ("tank_plant/process.py", "sample")
PROCESS_COMMAND = ("tank_plant/process.py", "command")
HOPS = (
    ("plant: integration (both stretches)", (INTEGRATION,), ()),
    ("plant: publish applied/level/true_level", (PLANT_SAMPLE,), (PROCESS_SAMPLE, PLANT_STATUS)),
    ("plant: /diagnostics", (PLANT_STATUS,), ()),
    ("plant: inlet_flow callback", (PLANT_COMMAND,), (PROCESS_COMMAND,)),
    ("estimator: filters (SamplePairing)", (("tank_estimator/pairing.py", "level"),
                                            ("tank_estimator/pairing.py", "applied_flow")), ()),
    ("estimator: publish estimates", (("tank_estimator/estimator_node.py", "_publish_estimate"),), ()),
    ("estimator: /diagnostics (graph queries)", (("tank_estimator/estimator_node.py", "_publish_diagnostics"),), ()),
    ("controller: solve (supervisor.step)", (("tank_mpc/supervisor.py", "step"),), ()),
    ("controller: publish inlet_flow", (), ()),  # filled from the publisher's calls, see attribute()
    ("controller: predicted_level", (("tank_mpc/controller_node.py", "_publish_prediction"),), ()),
    ("controller: /diagnostics", (("tank_mpc/controller_node.py", "_publish_decision"),), ()),
)
#: The callbacks the executor calls (entry points): their cumulative CPU is all Python work of the nodes.
CALLBACKS = (
    ("tank_plant/plant_node.py", "_on_realtime_sample"), ("tank_plant/plant_node.py", "_on_command"),
    ("tank_plant/plant_node.py", "_on_waiting_for_command"),
    ("tank_plant/ros/delivery.py", "__call__"), ("tank_estimator/estimator_node.py", "_on_applied_flow"),
    ("tank_estimator/estimator_node.py", "_on_wait_timer"), ("tank_estimator/estimator_node.py", "_publish_diagnostics"),
    ("tank_mpc/controller_node.py", "_on_estimate"), ("tank_mpc/controller_node.py", "_on_wall_deadline"),
    ("tank_mpc/controller_node.py", "_on_idle_status"), ("tank_mpc/controller_node.py", "_flush_reference_status"),
)


def _key_matches(key, suffix: str, name: str) -> bool:
    filename, _line, func = key
    return func == name and filename.replace(os.sep, "/").endswith(suffix)


def cumulative(stats: pstats.Stats, suffix: str, name: str) -> tuple[float, int]:
    """Cumulative CPU [s] and calls of the function(s) ``name`` in files ending with ``suffix``."""
    cpu, calls = 0.0, 0
    for key, (_cc, nc, _tt, ct, _callers) in stats.stats.items():
        if _key_matches(key, suffix, name):
            cpu, calls = cpu + ct, calls + nc
    return cpu, calls


def publish_cost(stats: pstats.Stats) -> tuple[float, int, float]:
    """All Publisher.publish calls: CPU [s], calls, and the CPU of those made by the controller's _run_sample."""
    total = calls = from_run = 0.0
    for key, (_cc, nc, _tt, ct, callers) in stats.stats.items():
        if _key_matches(key, "rclpy/publisher.py", "publish"):
            total, calls = total + ct, calls + nc
            for caller, (_c, _n, _t, c_ct) in callers.items():
                if _key_matches(caller, "tank_mpc/controller_node.py", "_run_sample"):
                    from_run += c_ct
    return total, int(calls), from_run


def attribute(stats: pstats.Stats, samples: float) -> dict:
    """ms of main-thread CPU per tank-sample per hop, and the callbacks' total."""
    ms = 1e3 / samples
    hops = {}
    for hop, plus, minus in HOPS:
        hops[hop] = ms * (sum(cumulative(stats, s, n)[0] for s, n in plus)
                          - sum(cumulative(stats, s, n)[0] for s, n in minus))
    publish_total, publish_calls, flow = publish_cost(stats)
    # _run_sample's direct publish calls are the flow (the other two go through their own methods).
    hops["controller: publish inlet_flow"] = ms * flow
    callbacks = ms * sum(cumulative(stats, s, n)[0] for s, n in CALLBACKS)
    return {"hops_ms": hops, "python_callbacks_ms": callbacks,
            "publish": {"calls_per_tank_sample": publish_calls / samples,
                        "us_per_call": 1e6 * publish_total / publish_calls if publish_calls else None}}


def publish_every_output() -> None:
    """The nodes as before tank_plant.ros.outputs: every monitoring output published, heard or not."""
    from tank_estimator import estimator_node
    from tank_mpc import controller_node
    from tank_plant import plant_node

    for module in (plant_node, estimator_node, controller_node):
        module.listened = lambda _publisher: True


def spin(executor, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)


def measure(args: argparse.Namespace) -> dict:
    import psutil
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from tank_bringup_scripts.fleet import ALL_NODES, Watcher, executor_class, node_factories, parse_nodes
    from tank_plant.model import load_tank_parameters
    from tank_plant.simulator import IntegratorSettings

    T_s = load_tank_parameters().T_s
    if args.publish_all:
        publish_every_output()
    rclpy.init(args=["--ros-args", "--log-level", "warn"], signal_handler_options=SignalHandlerOptions.NO)
    factories = node_factories(range(1, args.tanks + 1), parse_nodes(ALL_NODES), args.mode)
    if args.cvodes:  # the plants as before the fleet took the closed form
        factories = [partial(f.func, *f.args, **dict(f.keywords, integrator=IntegratorSettings()))
                     if "integrator" in f.keywords else f for f in factories]
    nodes = [f() for f in factories]
    executor = executor_class("events")()
    for node in nodes:
        executor.add_node(node)
    watcher = None if args.no_watcher else Watcher(args.tanks, "events")
    deadline = time.monotonic() + args.warmup
    while time.monotonic() < deadline or (watcher is not None and watcher.flowing() < args.tanks):
        executor.spin_once(timeout_sec=0.05)
        if watcher is not None:
            watcher.executor.spin_once(timeout_sec=0.0)
    process = psutil.Process()
    profiler = None if args.no_profile else cProfile.Profile(time.thread_time)
    cpu0, main0, wall0 = sum(process.cpu_times()[:2]), time.thread_time(), time.monotonic()
    watch_cpu = 0.0
    if profiler is not None:
        profiler.enable()
    end = wall0 + args.duration
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)
        if watcher is not None:
            t = time.thread_time()
            if profiler is not None:
                profiler.disable()
            watcher.executor.spin_once(timeout_sec=0.0)
            if profiler is not None:
                profiler.enable()
            watch_cpu += time.thread_time() - t
    if profiler is not None:
        profiler.disable()
    cpu1, main1, wall = sum(process.cpu_times()[:2]), time.thread_time(), time.monotonic() - wall0
    rss = process.memory_info().rss
    samples = args.tanks * wall / T_s
    main = main1 - main0 - watch_cpu
    result = {"tanks": args.tanks, "mode": args.mode, "publish_all": args.publish_all, "cvodes": args.cvodes, "duration_s": wall, "sample_time_s": T_s,
              "profiled": profiler is not None, "watcher": watcher is not None,
              "cpu_per_tank_sample_ms": 1e3 * (cpu1 - cpu0) / samples,
              "main_thread_ms": 1e3 * main / samples,
              "watcher_ms": 1e3 * watch_cpu / samples,
              "middleware_threads_ms": 1e3 * (cpu1 - cpu0 - (main1 - main0)) / samples,
              "rss_mb": rss / 2 ** 20, "rss_per_tank_mb": rss / 2 ** 20 / args.tanks,
              "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    if profiler is not None:
        stats = pstats.Stats(profiler)
        result.update(attribute(stats, samples))
        result["executor_and_rclpy_ms"] = result["main_thread_ms"] - result["python_callbacks_ms"]
        if args.pstats:
            stats.dump_stats(str(args.pstats))
    if watcher is not None:
        watcher.close()
    executor.shutdown(timeout_sec=0.5)
    for node in nodes:
        node.destroy_node()
    rclpy.try_shutdown()
    return result


def report(result: dict) -> str:
    lines = [f"{result['tanks']} tanks ({result['mode']}, {result['duration_s']:.0f} s"
             f"{', profiled' if result['profiled'] else ''}): "
             f"{result['cpu_per_tank_sample_ms']:.2f} ms CPU per tank-sample in the nodes' process "
             f"(main thread {result['main_thread_ms']:.2f}, middleware threads {result['middleware_threads_ms']:.2f}); "
             f"watcher {result['watcher_ms']:.2f} ms; RSS {result['rss_mb']:.0f} MB "
             f"({result['rss_per_tank_mb']:.2f} MB per tank)"]
    for hop, ms in result.get("hops_ms", {}).items():
        lines.append(f"  {hop:45s} {ms:6.3f} ms")
    if "executor_and_rclpy_ms" in result:
        lines.append(f"  {'python callbacks, total':45s} {result['python_callbacks_ms']:6.3f} ms")
        lines.append(f"  {'executor + rclpy outside the callbacks':45s} {result['executor_and_rclpy_ms']:6.3f} ms")
        pub = result["publish"]
        lines.append(f"  publications: {pub['calls_per_tank_sample']:.1f} per tank-sample, {pub['us_per_call']:.0f} us each")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fleet_cost", description=__doc__.splitlines()[0])
    parser.add_argument("--tanks", type=int, default=50)
    parser.add_argument("--mode", default="nmpc")
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--warmup", type=float, default=8.0)
    parser.add_argument("--no-watcher", action="store_true")
    parser.add_argument("--no-profile", action="store_true")
    parser.add_argument("--publish-all", action="store_true",
                        help="publish every monitoring output, heard or not (the nodes before tank_plant.ros.outputs)")
    parser.add_argument("--cvodes", action="store_true",
                        help="the plants integrate with CVODES (as the nodes on their own), not in closed form")
    parser.add_argument("--pstats", type=Path, help="dump the profile to this file")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    result = measure(args)
    print(report(result), flush=True)
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
