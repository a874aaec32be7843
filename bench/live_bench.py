"""The live server's cost (``make bench``, ``python -m bench.live_bench``): the real-time loop's
latency p99 with the live server and three WebSocket clients attached against without, in the
same run (the stack keeps running; the server and the clients come and go with the windows,
interleaved, REPEAT cycles of them), with a bootstrap interval of the difference over the
cycles and the machine's load in each window; and the live process's CPU at T_s = 2 s for one
tank and for the 100-tank fleet."""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

from bench.ros_support import (
    DOMAIN_BASE, FLEET_RSS_TANKS, LATENCY_SAMPLE_TIME, NODE_MODULES, Observer, distribution, ros_env, params_file,
    start_node, stop_nodes,
)
from tank_bringup_scripts.latency import judge_latencies
from tank_bringup_scripts.live import EXECUTOR, FORWARD
from tank_plant.ros.runner import EXECUTORS

#: Wall seconds of each latency window, and how many times a run goes through its windows (its
#: cycles): 11 cycles of "without with" give each state 2750 samples at T_s = 0.1 s, the p99 the
#: 28th largest, in about 11.5 minutes (start-up and stop of the server included).
WINDOW, REPEAT = 25.0, 11
#: Resamples of the cycles for the interval of a p99 difference, its level, and the generator's seed.
BOOTSTRAP, CONFIDENCE, SEED = 2000, 0.95, 20
#: A cycle is quiet when in none of its windows the processes other than the bench's took more
#: than this of the machine [%]: the comparison is made over the quiet cycles (and shown over
#: all), so that a neighbour's burst, which falls on whichever state is running, is not counted
#: as the view's cost.
QUIET_OTHERS = 5.0
#: The key of a window's raw samples, until they are pooled.
HOPS = "_samples"
CLIENTS = 3
#: Wall seconds over which the live process's CPU is taken, after its warm-up.
CPU_WINDOW = 60.0
CPU_WARMUP = 10.0
FLEET_STARTUP = 600.0
#: The target of issue 20: the server may add at most this to the latency p99 [s].
LATENCY_EXTRA_TARGET = 0.5e-3
DOMAIN = DOMAIN_BASE + 20


#: The states of the live bench's latency windows: the live server's scheduling policy, executor
#: and forwarding (None: not running) and its clients' policy (None: not running). ``with`` is the
#: server as ``run --live`` starts it (SCHED_IDLE, the EventsExecutor, forwarding after each flow:
#: see :mod:`tank_bringup_scripts.live`) with the clients, which stand for the operators'
#: machines, idle too; ``with-at-arrival`` is it forwarding each message as it arrives (as
#: before); ``old`` is the server as it was before it yielded (the loop's policy, the
#: SingleThreadedExecutor), clients likewise; the others take one change at a time.
STATES = {"without": (None, None), "old": (("normal", "single", "at-arrival"), "normal"),
          "server": (("idle", "events", FORWARD), None), "with": (("idle", "events", FORWARD), "idle"),
          "with-at-arrival": (("idle", "events", "at-arrival"), "idle"),
          "with-clients-normal": (("idle", "events", FORWARD), "normal"),
          "events-normal": (("normal", "events", "at-arrival"), "normal"),
          "single-idle": (("idle", "single", "at-arrival"), "normal"),
          "with-one-cpu": (("idle-last-cpu", "events", "at-arrival"), "idle-last-cpu")}
#: A policy's scheduling class and CPUs (None: all): ``idle-last-cpu`` keeps the view's threads
#: off the other CPUs, so that their caches stay the loop's.
POLICIES = {"idle": (os.SCHED_IDLE, None), "normal": (os.SCHED_OTHER, None),
            "idle-last-cpu": (os.SCHED_IDLE, {max(os.sched_getaffinity(0))})}
#: The windows of ``make bench``: the issue's comparison, in the same run.
DEFAULT_WINDOWS = ("without", "with")
PORT = 18765


def set_policy(pid: int, policy: str) -> None:
    """Every thread of process ``pid`` to ``policy`` (a key of :data:`POLICIES`)."""
    scheduler, cpus = POLICIES[policy]
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            os.sched_setscheduler(int(tid), scheduler, os.sched_param(0))
            os.sched_setaffinity(int(tid), cpus or os.sched_getaffinity(0))
        except ProcessLookupError:  # a thread that ended meanwhile
            pass


def policies(pid: int) -> set[int]:
    """The scheduling policies of the threads of process ``pid``."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out.add(os.sched_getscheduler(int(tid)))
        except ProcessLookupError:
            pass
    return out


class ClientsProcess:
    """:mod:`bench.live_clients` as a child process: ``n`` clients of ``url``."""

    def __init__(self, env: dict, url: str, n: int) -> None:
        self.process = subprocess.Popen([sys.executable, "-m", "bench.live_clients", url, str(n)], env=env,
                                        stdout=subprocess.PIPE, text=True, start_new_session=True)
        line = self.process.stdout.readline()
        if not line.startswith('{"connected"'):
            raise RuntimeError(f"the bench's clients did not connect to {url}: {line!r}")

    def counts(self) -> list[int]:
        """The messages each client got so far."""
        self.process.send_signal(signal.SIGUSR1)
        return json.loads(self.process.stdout.readline())["counts"]

    def stop(self) -> list[int]:
        """Stop the clients; the messages each got."""
        self.process.send_signal(signal.SIGINT)
        out, _ = self.process.communicate(timeout=10.0)
        return json.loads(out.strip().splitlines()[-1])["counts"]


def _live(env: dict, work: Path, port: int, namespaces: list[str], params: list[str], name: str,
          executor: str = EXECUTOR, forward: str = FORWARD) -> subprocess.Popen:
    """The live node (``--namespace NAMESPACES --port PORT --executor EXECUTOR --forward FORWARD``) as
    ``python -m`` child, its log ``work/NAME.log``."""
    return subprocess.Popen([sys.executable, "-m", "tank_bringup_scripts.live", "--namespace", *namespaces, "--port",
                             str(port), "--executor", executor, "--forward", forward, "--ros-args", *params], env=env,
                            stdout=open(work / f"{name}.log", "w"), stderr=subprocess.STDOUT, start_new_session=True)


def _wait_ready(live: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while "live ready" not in log.read_text():
        if live.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the live server did not start: {log.read_text()[-2000:]}")
        time.sleep(0.1)


def _cpu(process: psutil.Process, seconds: float) -> float:
    """The process's CPU (all threads) over ``seconds`` of wall time, in percent of one core."""
    before, start = process.cpu_times(), time.monotonic()
    time.sleep(seconds)
    after, wall = process.cpu_times(), time.monotonic() - start
    return 100.0 * ((after.user + after.system) - (before.user + before.system)) / wall


def _cpu_seconds(pids: dict[str, int]) -> dict[str, float]:
    out = {}
    for name, pid in pids.items():
        times = psutil.Process(pid).cpu_times()
        out[name] = times.user + times.system + times.children_user + times.children_system
    return out


class HopObserver(Observer):
    """The bench's observer, with the estimator's publication of each estimate too (the hop
    level -> estimate -> flow)."""

    def __init__(self, domain: int) -> None:
        super().__init__(domain, ["/tank"])
        from sensor_msgs.msg import JointState

        from tank_plant.ros.delivery import WithMessageInfo
        from tank_plant.ros.names import DATA_QOS

        self.published["/tank"]["state_estimate"] = []
        self.arrivals["/tank"]["state_estimate"] = []

        def record(_msg, message_info) -> None:
            self.arrivals["/tank"]["state_estimate"].append(time.time())
            self.published["/tank"]["state_estimate"].append(message_info["source_timestamp"] / 1e9)

        self.node.create_subscription(JointState, "/tank/state_estimate", WithMessageInfo(record), DATA_QOS)


def _window(observer: HopObserver, pids: dict[str, int], seconds: float) -> dict:
    """One latency window: the loop's latency (level -> flow, by the DDS source timestamps), its
    two hops (level -> the estimator's estimate -> the controller's flow), each process's CPU."""
    load = os.getloadavg()[0]
    observer.clear()
    cpu_before, busy_before, start = _cpu_seconds(pids), psutil.cpu_times(), time.monotonic()
    observer.spin_for(seconds)
    cpu_after, busy_after, wall = _cpu_seconds(pids), psutil.cpu_times(), time.monotonic() - start
    end = time.time()
    observer.spin_for(LATENCY_SAMPLE_TIME)  # the flow of the last level
    published = observer.published["/tank"]
    levels = [t for t in published["level"] if t <= end]
    deadline = LATENCY_SAMPLE_TIME / 2
    latencies, missed = judge_latencies(levels, published["inlet_flow"], deadline, deadline)
    to_estimate, _ = judge_latencies(levels, published["state_estimate"], deadline, deadline)
    estimates = [t for t in published["state_estimate"] if t <= end]
    to_flow, _ = judge_latencies(estimates, published["inlet_flow"], deadline, deadline)
    idle = lambda t: t.idle + t.iowait  # noqa: E731
    machine = 100.0 * (1.0 - (idle(busy_after) - idle(busy_before)) /
                       (sum(busy_after) - sum(busy_before)))
    cpu = {n: 100.0 * (cpu_after[n] - cpu_before[n]) / wall for n in pids}
    return {"samples": len(levels), "missed": len(missed), "latency_s": distribution(latencies),
            "level_to_estimate_s": distribution(to_estimate), "estimate_to_flow_s": distribution(to_flow),
            "cpu_percent": cpu, "machine_busy_percent": machine, "load_before": load,
            "others_busy_percent": machine - sum(cpu.values()) / psutil.cpu_count(),
            HOPS: {"latency_s": latencies, "level_to_estimate_s": to_estimate, "estimate_to_flow_s": to_flow}}


def _pooled(windows: list[dict]) -> dict:
    """Per state: the distributions over all its windows' samples."""
    raw: dict[str, dict[str, list[float]]] = {}
    for w in windows:
        for key, values in w[HOPS].items():
            raw.setdefault(w["state"], {}).setdefault(key, []).extend(values)
    return {state: {key: distribution(values) for key, values in hops.items()} for state, hops in raw.items()}


def p99_intervals(windows: list[dict], states: tuple[str, ...], reference: str = "without",
                  resamples: int = BOOTSTRAP, confidence: float = CONFIDENCE, seed: int = SEED) -> dict:
    """Bootstrap intervals over the run's cycles (each cycle: one window of each of ``states``, in
    order): the cycles are drawn with replacement, each state's latencies pooled over the drawn
    cycles, and its p99 and its p99 minus ``reference``'s taken; the ``confidence`` interval of
    each, by percentiles of ``resamples`` draws. Drawing whole cycles keeps what varies from window
    to window (the machine's load) in the interval, and each state's windows with their neighbours."""
    import numpy as np

    cycles = [windows[i:i + len(states)] for i in range(0, len(windows) - len(states) + 1, len(states))]
    samples = {s: [np.asarray(c[k][HOPS]["latency_s"]) for c in cycles] for k, s in enumerate(states)}
    draws = np.random.default_rng(seed).integers(0, len(cycles), size=(resamples, len(cycles)))
    p99 = {s: np.array([np.percentile(np.concatenate([samples[s][i] for i in d]), 99) for d in draws])
           for s in states}
    tail = 100.0 * (1.0 - confidence) / 2.0
    interval = lambda v: [float(np.percentile(v, tail)), float(np.percentile(v, 100.0 - tail))]  # noqa: E731
    out = {"cycles": len(cycles), "resamples": resamples, "confidence": confidence,
           "p99_s": {s: interval(v) for s, v in p99.items()}}
    if reference in states:
        out["extra_p99_s"] = {s: interval(p99[s] - p99[reference]) for s in states if s != reference}
    return out


def _compared(windows: list[dict], states: tuple[str, ...]) -> dict:
    """Over ``windows`` (whole cycles of ``states``): each state's pooled distributions, its p99
    minus without's, and their bootstrap intervals."""
    pooled = _pooled(windows)
    p99 = {state: hops["latency_s"]["p99"] for state, hops in pooled.items()}
    out = {"pooled": pooled, "intervals": p99_intervals(windows, states)}
    if "without" in p99:
        out["extra_p99_s"] = {k: v - p99["without"] for k, v in p99.items() if k != "without"}
    return out


def latency_windows(work: Path, windows: tuple[str, ...] = DEFAULT_WINDOWS, seconds: float = WINDOW,
                    repeat: int = REPEAT) -> dict:
    """The loop at T_s = LATENCY_SAMPLE_TIME in real time, one stack through ``windows`` (keys of
    :data:`STATES`, in order) ``repeat`` times over, interleaved so that a drift of the machine's
    load falls on every state alike: the server and the clients start when a window needs them,
    stop when one no longer does, and get their window's scheduling policy. Each state's
    distributions are pooled over its windows (``pooled``); ``extra_p99_s`` compares those."""
    env = ros_env(DOMAIN)
    started = time.monotonic()
    params = ["--params-file", str(params_file(work, LATENCY_SAMPLE_TIME))]
    observer = HopObserver(DOMAIN)
    processes = {name: start_node(module, params, env, work / f"{name}.log") for name, module in NODE_MODULES.items()}
    live = clients = live_kind = None
    out = {"sample_time_s": LATENCY_SAMPLE_TIME, "window_s": seconds, "states": list(windows), "windows": [],
           "client_messages": []}
    try:
        observer.spin_for(5.0)
        for label in windows * repeat:
            live_state, clients_policy = STATES[label]
            live_policy, *kind = live_state or (None, None, None)
            if clients is not None and (clients_policy is None or kind != live_kind):
                out["client_messages"].append(clients.stop())
                clients = None
            if live is not None and kind != live_kind:
                stop_nodes([live])
                live = None
            if live is None and live_policy is not None:
                live = _live(env, work, PORT, ["/tank"], params, "live", *kind)
                _wait_ready(live, work / "live.log")
            live_kind = kind
            if clients is None and clients_policy is not None:
                clients = ClientsProcess(env, f"ws://127.0.0.1:{PORT}", CLIENTS)
            if live is not None:
                set_policy(live.pid, live_policy)
            if clients is not None:
                set_policy(clients.process.pid, clients_policy)
            observer.spin_for(3.0)
            pids = {name: p.pid for name, p in processes.items()} | {"bench": os.getpid()}
            pids |= {"live": live.pid} if live is not None else {}
            pids |= {"clients": clients.process.pid} if clients is not None else {}
            out["windows"].append({"state": label, **_window(observer, pids, seconds)})
        if clients is not None:
            out["client_messages"].append(clients.stop())
            clients = None
    finally:
        if clients is not None:
            clients.process.kill()
            clients.process.wait()
        stop_nodes([*processes.values(), *([live] if live is not None else [])])
        observer.close()
    out["wall_s"] = time.monotonic() - started
    out |= _compared(out["windows"], windows)
    cycles = [out["windows"][i:i + len(windows)] for i in range(0, len(out["windows"]), len(windows))]
    quiet = [c for c in cycles if max(w["others_busy_percent"] for w in c) <= QUIET_OTHERS]
    out["quiet"] = {"others_limit_percent": QUIET_OTHERS, "cycles": len(quiet),
                    **(_compared([w for c in quiet for w in c], windows) if quiet else {})}
    for w in out["windows"]:  # the raw samples leave the windows
        w["p99_s"] = w["latency_s"]["p99"]
        del w[HOPS]
    return out


def cpu_one_tank(work: Path) -> dict:
    """The live process's CPU with one tank at T_s = 2 s and three clients (idle, as in ``with``)."""
    env = ros_env(DOMAIN + 1)
    params = ["--params-file", str(params_file(work, 2.0))]
    processes = {name: start_node(module, params, env, work / f"cpu_{name}.log") for name, module in NODE_MODULES.items()}
    live = _live(env, work, PORT + 2, ["/tank"], params, "cpu_live")
    clients = counts = None
    try:
        _wait_ready(live, work / "cpu_live.log")
        clients = ClientsProcess(env, f"ws://127.0.0.1:{PORT + 2}", CLIENTS)
        set_policy(clients.process.pid, "idle")
        time.sleep(CPU_WARMUP)
        cpu = _cpu(psutil.Process(live.pid), CPU_WINDOW)
        counts, clients = clients.stop(), None
    finally:
        if clients is not None:
            clients.process.kill()
        stop_nodes([*processes.values(), live])
    return {"tanks": 1, "sample_time_s": 2.0, "clients": CLIENTS, "cpu_percent": cpu, "client_messages": counts}


def cpu_fleet(work: Path, tanks: int = FLEET_RSS_TANKS, executors: tuple[str, ...] = (EXECUTOR,)) -> dict:
    """The live process's CPU with the fleet's ``tanks`` tanks in real time (T_s = 2 s), three
    clients (idle, as in ``with``), for each of ``executors`` in turn: the fleet runs without its
    own ``--live`` and the live node is started as ``fleet --live`` starts it, with every tank's
    namespace, plus ``--executor``."""
    env = ros_env(DOMAIN + 2)
    fleet = subprocess.Popen([sys.executable, "-m", "tank_bringup_scripts.fleet", "--tanks", str(tanks), "--no-watch",
                              "--domain-id", str(DOMAIN + 2)], env=env,
                             stdout=open(work / "fleet.log", "w"), stderr=subprocess.STDOUT, start_new_session=True)
    namespaces = [f"/tank{i}" for i in range(1, tanks + 1)]
    out = {"tanks": tanks, "sample_time_s": 2.0, "clients": CLIENTS, "executors": {}}
    live = clients = None
    try:
        for executor in executors:
            live = _live(env, work, PORT + 4, namespaces, [], f"fleet_live_{executor}", executor)
            _wait_ready(live, work / f"fleet_live_{executor}.log", FLEET_STARTUP)
            clients = ClientsProcess(env, f"ws://127.0.0.1:{PORT + 4}", CLIENTS)
            set_policy(clients.process.pid, "idle")
            deadline = time.monotonic() + FLEET_STARTUP
            while min(clients.counts()) < tanks * 10 and time.monotonic() < deadline:  # every tank's samples flowing
                time.sleep(1.0)
            time.sleep(CPU_WARMUP)
            process = psutil.Process(live.pid)
            cpu = _cpu(process, CPU_WINDOW)
            out["executors"][executor] = {"cpu_percent": cpu, "rss_mb": process.memory_info().rss / 2**20,
                                          "client_messages": clients.stop()}
            clients = None
            stop_nodes([live])
            live = None
    finally:
        if clients is not None:
            clients.process.kill()
        stop_nodes([fleet, *([live] if live is not None else [])])
    out["cpu_percent"] = out["executors"][executors[0]]["cpu_percent"]
    return out


def run(results: dict | None = None, fleet_tanks: int = FLEET_RSS_TANKS, windows: tuple[str, ...] = DEFAULT_WINDOWS,
        parts: tuple[str, ...] = ("latency", "cpu_one_tank", "cpu_fleet"), runs: int = 1,
        fleet_executors: tuple[str, ...] = (EXECUTOR,), repeat: int = REPEAT, seconds: float = WINDOW) -> dict:
    section = {}
    with tempfile.TemporaryDirectory(prefix="tank_live_bench_") as tmp:
        work = Path(tmp)
        if "latency" in parts:
            section["latency_runs"] = [latency_windows(work, windows, seconds, repeat) for _ in range(runs)]
        if "cpu_one_tank" in parts:
            section["cpu_one_tank"] = cpu_one_tank(work)
        if "cpu_fleet" in parts:
            section["cpu_fleet"] = cpu_fleet(work, fleet_tanks, fleet_executors)
    if results is not None:
        results["live"] = section
    return section


def markdown_lines(live: dict) -> list[str]:
    ms = lambda d: f"{d['median'] * 1e3:.2f} / {d['p99'] * 1e3:.2f} / {d['max'] * 1e3:.2f}"  # noqa: E731
    hop = lambda d: f"{d['median'] * 1e3:.2f} / {d['p99'] * 1e3:.2f}"  # noqa: E731
    span = lambda v: f"{v[0] * 1e3:.2f} to {v[1] * 1e3:.2f}"  # noqa: E731
    lines = ["## Live server", ""]
    for k, lat in enumerate(live.get("latency_runs", []), 1):
        windows, intervals = lat["windows"], lat["intervals"]
        loads = [w["load_before"] for w in windows]
        others = [max(w["others_busy_percent"], 0.0) for w in windows]  # below 0: the two counts' jitter
        order = " ".join(lat["states"])
        lines += [f"Run {k}: real time, T_s = {lat['sample_time_s']} s, {intervals['cycles']} cycles of ({order}), "
                  f"{lat['window_s']:g} s a window, in one run of the stack ({lat['wall_s'] / 60:.1f} min); load "
                  f"average before the windows {min(loads):.1f}-{max(loads):.1f}, the machine busy with other "
                  f"processes than the bench's {min(others):.0f}-{max(others):.0f} % (mean "
                  f"{sum(others) / len(others):.0f} %); each state pooled over its windows, intervals "
                  f"{intervals['confidence']:.0%} by a bootstrap of the cycles:", "",
                  "| state | samples | missed | latency median / p99 / max [ms] | p99 interval | window p99s min-max | "
                  "level -> estimate median / p99 | estimate -> flow median / p99 | "
                  "CPU % (plant, estimator, controller, live, clients) | p99 - without [ms] (interval) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for state, pooled in lat["pooled"].items():
            own = [w for w in windows if w["state"] == state]
            cpu = {n: sum(w["cpu_percent"][n] for w in own) / len(own) for n in own[0]["cpu_percent"]}
            extra, extra_interval = lat.get("extra_p99_s", {}).get(state), intervals.get("extra_p99_s", {}).get(state)
            lines.append(f"| {state} | {sum(w['samples'] for w in own)} | {sum(w['missed'] for w in own)} | "
                         f"{ms(pooled['latency_s'])} | {span(intervals['p99_s'][state])} | "
                         f"{min(w['p99_s'] for w in own) * 1e3:.2f}-{max(w['p99_s'] for w in own) * 1e3:.2f} | "
                         f"{hop(pooled['level_to_estimate_s'])} | {hop(pooled['estimate_to_flow_s'])} | "
                         + ", ".join(f"{cpu[n]:.1f}" if n in cpu else "-" for n in
                                     ("plant", "estimator", "controller", "live", "clients"))
                         + " | " + ("" if extra is None else f"{extra * 1e3:+.2f} ({span(extra_interval)})") + " |")
        quiet = lat["quiet"]
        lines += ["", f"Over the quiet cycles (others at most {quiet['others_limit_percent']:g} % of the machine in "
                      f"each window): {quiet['cycles']} of {intervals['cycles']}" + "".join(
                          f"; {state} p99 {quiet['pooled'][state]['latency_s']['p99'] * 1e3:.2f} ms"
                          + (f", - without {extra * 1e3:+.2f} ms ({span(quiet['intervals']['extra_p99_s'][state])})"
                             if state != "without" else "")
                          for state, extra in [("without", None), *quiet.get("extra_p99_s", {}).items()]
                          if state in quiet.get("pooled", {})) + ".", ""]
    if "cpu_one_tank" in live or "cpu_fleet" in live:
        lines += ["| live process CPU, T_s = 2 s, 3 clients | % of one core |", "|---|---|"]
        lines += [f"| 1 tank | {live['cpu_one_tank']['cpu_percent']:.1f} |"] if "cpu_one_tank" in live else []
        fleet = live.get("cpu_fleet", {"executors": {}})
        lines += [f"| {fleet['tanks']} tanks (fleet), {executor} executor | {e['cpu_percent']:.1f} |"
                  for executor, e in fleet["executors"].items()]
        lines.append("")
    lines.append(f"Target: p99 with - without <= {LATENCY_EXTRA_TARGET * 1e3:g} ms.")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.live_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--fleet-tanks", type=int, default=FLEET_RSS_TANKS)
    parser.add_argument("--windows", nargs="+", choices=STATES, default=list(DEFAULT_WINDOWS),
                        help="the latency windows of one run, in order (see STATES)")
    parser.add_argument("--runs", type=int, default=1, help="how many runs of the stack for the latency windows")
    parser.add_argument("--repeat", type=int, default=REPEAT, help="how many times a run goes through its windows")
    parser.add_argument("--window", type=float, default=WINDOW, help="wall seconds of each latency window")
    parser.add_argument("--parts", nargs="+", choices=("latency", "cpu_one_tank", "cpu_fleet"),
                        default=["latency", "cpu_one_tank", "cpu_fleet"])
    parser.add_argument("--fleet-executors", nargs="+", choices=EXECUTORS, default=[EXECUTOR],
                        help="the live node's executors measured in turn on the fleet")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args(argv)
    out = run(fleet_tanks=args.fleet_tanks, windows=tuple(args.windows), parts=tuple(args.parts), runs=args.runs,
              fleet_executors=tuple(args.fleet_executors), repeat=args.repeat, seconds=args.window)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))
    print("\n".join(markdown_lines(out)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
