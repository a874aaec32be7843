"""A fleet of tanks in real time, several tanks' nodes composed in each process.

``python -m tank_bringup_scripts.fleet --tanks K --mode nmpc|lmpc [--duration S]
[--domain-id D] [--processes P] [--json FILE] [--network-discovery] [--nodes KINDS]``
runs K tanks in the namespaces /tank1 ... /tankK on the wall clock (the plant in
``realtime``, T_s of tank.yaml), their nodes spread over P child processes (default:
one per core, at most one per TANKS_PER_PROCESS tanks), each child one executor with the
ordinary node classes (separate rclpy nodes; rclpy's EventsExecutor unless ``--executor
single``, which costs several times the CPU: it rebuilds its wait set of every entity
of every node on each wake-up). The nodes have no parameter services, /rosout or type
description service unless ``--parameter-services`` (see :func:`node_factories`). The
children run with this Python, each in its own process group, and get SIGINT when this
process dies; SIGINT or SIGTERM here stops all of them (SIGKILL for those still running
after STOP_TIMEOUT s plus STOP_TIME_PER_TANK s per tank of the largest child).

A watcher in this process (outside the fleet) subscribes to every /tankN/level and
/tankN/inlet_flow (best effort, :func:`watch_qos`). Once every tank has published a flow,
then every tank's last SETTLE_SAMPLES samples were on time (at most SETTLE_TIMEOUT s more:
the children work off their start-up), and ``--warmup`` seconds have passed, it counts
over ``--duration`` seconds, per tank and sample, whether the flow of the sample came on
time: a flow received within T_s/2 after the sample's measured level (times of reception by the watcher's DDS reader; the sample's flow is the first one
received after the level was published, so a flow that reached the watcher before its own
level is on time). A sample is missed if its flow came later or not at all, or if its level
never came (a gap in the levels). Each missed sample is listed with the transit times
(reception minus DDS source timestamp) of its level and flows. From psutil,
over the same window, the CPU time of the children (user + system) gives the cost per
tank and sample,

    CPU per tank-sample [ms] = 1000 * (sum of the children's CPU time [s]) / (K * duration / T_s),

and their resident memory at the end of the window RSS total and per tank [MB]; the same
for this process (the watcher: its DDS threads serve 2K subscriptions), and the machine's
1-min load average at the window's start and end.
``--tanks`` takes a list (``20,50,100``): one fleet after the other, and the largest K
with 0 missed samples. ``--json FILE`` writes all of it.

Across machines: ``--network-discovery`` (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET and the
network profile instead of the loopback-only one, see tank_bringup_scripts.discovery;
ROS_STATIC_PEERS from the environment is passed on) and ``--nodes``, e.g.
``--nodes plants`` on one machine and ``--nodes estimators,controllers`` on another
(controllers come with their reference publishers); ``--no-watch`` runs the nodes only,
until SIGINT or SIGTERM.
"""
from __future__ import annotations

import argparse
import bisect
import json
import math
import os
import signal
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from tank_bringup_scripts import secure_links, tunnel
from tank_bringup_scripts.latency import judge_latencies
from tank_bringup_scripts.live_options import add_live_arguments, start_live
from tank_bringup_scripts.run import DEFAULT_DOMAIN_ID, Stack, clear_stale_domain, stack_environment
from tank_plant.modes import MODES
from tank_plant.ros.delivery import WithMessageInfo

#: Node kinds by the names ``--nodes`` takes.
NODE_GROUPS = {
    "plants": ("plant",),
    "estimators": ("estimator",),
    "controllers": ("reference_publisher", "controller"),
}
ALL_NODES, NO_NODES = "all", "none"
#: The order in which each child builds one tank's nodes (tank by tank): the plant last.
NODE_ORDER = ("reference_publisher", "estimator", "controller", "plant")
EXECUTORS = ("events", "single")
#: Default number of children: one per core, but none for fewer than this many tanks (on this
#: 2-core machine 50 tanks take a fifth of a core in one child, which has about 135 MB of RSS
#: plus 3.6 MB per tank).
TANKS_PER_PROCESS = 50
#: Wall seconds the steady window lasts by default, and the warm-up before it.
DEFAULT_DURATION = 60.0
DEFAULT_WARMUP = 10.0
#: Wall seconds allowed until every tank has published its first flow (1 000 tanks in two
#: children took 455 s on this 2-core machine: the start-up grows with K squared, docs/fleet.md).
STARTUP_TIMEOUT = 660.0
#: Wall seconds from the stop request until every child is gone (SIGKILL for the rest), plus
#: STOP_TIME_PER_TANK for each tank of the largest child (100 tanks in one child took 7 s).
STOP_TIMEOUT = 10.0
STOP_TIME_PER_TANK = 0.15
#: rclpy's parameter that switches a node's type description service on or off.
START_TYPE_DESCRIPTION_SERVICE = "start_type_description_service"
#: A flow is on time if it is received within this fraction of T_s after its sample's level.
DEADLINE_FRACTION = 0.5
#: Levels further apart than this many sample times mean that samples in between never came.
GAP_FACTOR = 1.5
#: The window's warm-up begins once every tank has had this many samples in a row on time, or
#: SETTLE_TIMEOUT wall seconds after every tank's first flow (an overloaded fleet never is).
SETTLE_SAMPLES = 3
SETTLE_TIMEOUT = 60.0
#: At most this many missed samples are listed one by one in the JSON.
MISSED_LISTED = 100
#: How long the watcher's executor waits for a message per turn [s].
WATCH_SPIN = 0.05
MEGABYTE = 2 ** 20


def namespace(tank: int) -> str:
    return f"/tank{tank}"


def parse_tanks(text: str) -> list[int]:
    """``"20,50,100"`` -> [20, 50, 100] (each >= 1)."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of tanks or a list like 20,50,100, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"numbers of tanks must be >= 1, got {text!r}")
    return values


def parse_nodes(text: str) -> tuple[str, ...]:
    """``"estimators,controllers"`` -> the node kinds to run here (``all``: every kind, ``none``: no node)."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == [ALL_NODES]:
        names = list(NODE_GROUPS)
    elif names == [NO_NODES]:
        return ()
    unknown = [n for n in names if n not in NODE_GROUPS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"--nodes takes {ALL_NODES}, {NO_NODES} or a list of "
                                         f"{', '.join(NODE_GROUPS)}; got {text!r}")
    return tuple(kind for name in NODE_GROUPS if name in names for kind in NODE_GROUPS[name])


def default_processes(tanks: int) -> int:
    """One child per core, at most one per TANKS_PER_PROCESS tanks (at least one)."""
    return max(1, min(os.cpu_count() or 1, math.ceil(tanks / TANKS_PER_PROCESS)))


def partition(tanks: int, processes: int) -> list[range]:
    """Tanks 1..``tanks`` in ``processes`` contiguous ranges of nearly equal size."""
    processes = max(1, min(processes, tanks))
    size, extra = divmod(tanks, processes)
    out, first = [], 1
    for i in range(processes):
        n = size + (1 if i < extra else 0)
        out.append(range(first, first + n))
        first += n
    return out


# -- the child: several tanks' nodes in one executor ------------------------------------------

def node_factories(tanks: Iterable[int], kinds: Sequence[str], mode: str, parameter_services: bool = False) -> list:
    """One factory per node: each tank's nodes of ``kinds`` in its namespace, tank by tank, each
    tank's plant after its other nodes. The child's executor spins while it builds
    (:func:`tank_plant.ros.runner.run_nodes`), so a tank runs its loop from the moment its
    plant exists while the next tanks are built.

    Without ``parameter_services`` the nodes have no parameter services, no /rosout publisher
    and no type description service (their log goes to the child's log file): 7 services and
    a publisher less per node, about half of its DDS endpoints; and the lifecycle nodes no
    lifecycle services (5 more; rcl makes their transition-event publisher in any case): they
    start configured and active (``autostart``) and stay so. All nodes of a process share
    one DDS participant, where creating or deleting an endpoint costs more the more endpoints
    it has: 50 tanks in one process were torn down in 1.2 s so, in 15 s with the services.

    The plants integrate in closed form (:mod:`tank_plant.exact_level`: 6 us a step against
    0.2 ms for CVODES, and within 1e-15 m of a DOP853 integration at rtol 1e-14)."""
    from rclpy.lifecycle import LifecycleNode
    from rclpy.parameter import Parameter

    from tank_bringup_scripts.reference_publisher import ReferencePublisher
    from tank_estimator.estimator_node import EstimatorNode
    from tank_mpc.controller_node import ControllerNode
    from tank_plant.plant_node import PlantNode
    from tank_plant.simulator import EXACT, IntegratorSettings

    classes = {"reference_publisher": ReferencePublisher, "estimator": EstimatorNode,
               "controller": ControllerNode, "plant": PlantNode}
    overrides = {"plant": [Parameter("clock_mode", value="realtime")], "controller": [Parameter("mode", value=mode)]}
    options = {} if parameter_services else {"start_parameter_services": False, "enable_rosout": False}
    lean = [] if parameter_services else [Parameter(START_TYPE_DESCRIPTION_SERVICE, value=False)]
    own = {"plant": {"integrator": IntegratorSettings(method=EXACT)}}
    if not parameter_services:
        for kind, cls in classes.items():
            if issubclass(cls, LifecycleNode):
                own.setdefault(kind, {})["enable_communication_interface"] = False
    return [partial(classes[kind], namespace=namespace(tank), parameter_overrides=overrides.get(kind, []) + lean,
                    **options, **own.get(kind, {}))
            for tank in tanks for kind in NODE_ORDER if kind in kinds]


def executor_class(name: str):
    """The executor class of ``--executor`` NAME (events: rclpy's EventsExecutor)."""
    from tank_plant.ros.runner import EXECUTORS

    return EXECUTORS[name]


def run_worker(args: argparse.Namespace) -> int:
    from tank_plant.ros.runner import run_nodes

    first, last = (int(v) for v in args.worker.split("-"))
    return run_nodes(node_factories(range(first, last + 1), args.nodes, args.mode, args.parameter_services),
                     ["--ros-args", "--log-level", args.log_level], executor_class=executor_class(args.executor))


# -- the watcher ---------------------------------------------------------------------------------

@dataclass
class TankTiming:
    """Times [s] at which the watcher received one tank's levels and flows, and for each
    reception time the time its writer published the message (the DDS source timestamp, when
    known), so that a missed sample tells which of its messages was late."""

    levels: list[float] = field(default_factory=list)
    flows: list[float] = field(default_factory=list)
    sent: dict[float, float] = field(default_factory=dict)

    def transit(self, received: float) -> str:
        """``"0.012 s in transit"`` for a message received at ``received`` (its reception minus
        its source timestamp), or ``"transit unknown"``."""
        sent = self.sent.get(received)
        return "transit unknown" if sent is None else f"{received - sent:.3f} s in transit"

    def transits(self, received: list[float], start: float, end: float) -> list[float]:
        """Reception minus source timestamp [s] of the messages of ``received`` (this tank's
        levels or flows) received in [start, end)."""
        return [t - self.sent[t] for t in received if start <= t < end and t in self.sent]


@dataclass(frozen=True)
class WindowResult:
    """One tank over the window: samples (levels received, plus those that never came), the
    latency [s] from each level to its sample's flow (if one came within T_s; negative if the
    flow reached the watcher before its level did), the missed samples as (seconds into the
    window, what went wrong), and how many samples' flows overtook their level."""

    samples: int
    latencies: list[float]
    missed: list[tuple[float, str]]
    overtaken: int = 0


def judge_window(timing: TankTiming, start: float, end: float, T_s: float) -> WindowResult:
    """The samples whose level came in [start, end): on time if the sample's flow came within
    DEADLINE_FRACTION*T_s after the level. The sample's flow is the first flow received after
    the level was published (its source timestamp; else its reception): the level reaches the
    watcher by another path than the flow computed from it and may come after that flow (in
    the TLS mode a level's transit to the watcher on its own host reached 21 ms, the loop's
    median is 5 to 7 ms); that flow is then on time (latency <= 0), and the next sample's flow,
    T_s later, is not this sample's. (A flow of the sample before received
    after this level was published would count here too, but was missed there already.)
    A level that never came (a gap of more than GAP_FACTOR*T_s between levels, or none after
    the last one) is missed at the time it was due, t_a + j*T_s, if that lies in
    [start, end - T_s/2) (a level due in the last half sample may come after the window)."""
    levels = sorted(timing.levels)
    flows = sorted(timing.flows)
    deadline = DEADLINE_FRACTION * T_s
    inside = [t for t in levels if start <= t < end]
    latencies, late = judge_latencies(inside, flows, deadline, T_s, after=[timing.sent.get(t, t) for t in inside])
    missed = [(t - start, what + _circumstances(timing, t, flows, bisect.bisect_right(flows, timing.sent.get(t, t))))
              for t, what in late]
    overtaken = sum(latency < 0 for latency in latencies)
    due = []  # when the levels that never came were due
    for a, b in zip(levels, levels[1:]):
        if b - a > GAP_FACTOR * T_s:
            due += [a + j * T_s for j in range(1, round((b - a) / T_s))]
    last = levels[-1] if levels else start - T_s
    due += [last + j * T_s for j in range(1, math.ceil((end - last) / T_s) + 1)]
    never = [t for t in due if start <= t < end - T_s / 2]
    missed += [(t - start, "no level") for t in never]
    return WindowResult(len(inside) + len(never), latencies, sorted(missed), overtaken)


def settled(timings: Iterable[TankTiming], now: float, T_s: float) -> bool:
    """Whether every tank's last SETTLE_SAMPLES samples whose deadline has passed by ``now``
    were on time (by :func:`judge_window`: no late flow, no level that never came). A fleet
    works off a backlog after its start-up (its children build every node before their
    executors spin; at K = 700 their main threads ran at 100 % for seconds after the last
    tank's first flow), and the window measures steady running, so it waits for this."""
    end = now - DEADLINE_FRACTION * T_s
    start = end - SETTLE_SAMPLES * T_s
    for timing in timings:
        result = judge_window(timing, start, end, T_s)
        if result.missed or result.samples < SETTLE_SAMPLES - 1:
            return False
    return True


def _circumstances(timing: TankTiming, level: float, flows: list[float], i: int) -> str:
    """What a missed sample's messages did: the level's transit, that of the flow judged and
    of the flow received before it."""
    parts = [f"the level {timing.transit(level)}"]
    if i < len(flows):
        parts.append(f"the flow judged {timing.transit(flows[i])}")
    if 0 < i <= len(flows):
        parts.append(f"the flow before it received {level - flows[i - 1]:.3f} s before the level, "
                     f"{timing.transit(flows[i - 1])}")
    return f" ({'; '.join(parts)})"


def reception_times(times: list[float], sent: dict[float, float]) -> WithMessageInfo:
    """A subscription callback that appends the message's reception time [s, system clock] to
    ``times``: the time the DDS reader stamped in the message info (else the present time), so
    that the watcher's own executor does not blur the latencies; and records in ``sent`` when
    its writer published it (the source timestamp)."""
    def received(_msg, message_info) -> None:
        stamp = message_info.get("received_timestamp") or 0
        at = stamp / 1e9 if stamp > 0 else time.time()
        times.append(at)
        source = message_info.get("source_timestamp") or 0
        if source > 0:
            sent[at] = source / 1e9
    return WithMessageInfo(received)


def watch_qos():
    """The watcher's subscriptions: best effort, so that the loop's reliable writers keep no
    reliability state for the watcher (no heartbeats, acknowledgements and repairs to it).
    With reliable ones, at K = 700 the DDS threads that served the watcher took 0.62 of a core
    in its process and 0.36 in each child and saturated the machine; best effort, 0.06 cores
    in all (docs/fleet.md). A message lost on its way to the watcher counts as a missed
    sample, so the judgement stays strict."""
    from tank_plant.ros.names import OBSERVER_QOS

    return OBSERVER_QOS


class Watcher:
    """An rclpy node in this process (its own context and executor, the EventsExecutor: a wait
    set of 2K subscriptions rebuilt on every message and graph event would cost a core at
    K = 150) that records, per tank, when each level and each flow was received."""

    def __init__(self, tanks: int, executor: str) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Float64

        from tank_plant.ros.names import Topics

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node("fleet_watcher", context=self.context, start_parameter_services=False)
        self.executor = executor_class(executor)(context=self.context)
        self.executor.add_node(self.node)
        self.timing = {tank: TankTiming() for tank in range(1, tanks + 1)}
        for tank, timing in self.timing.items():
            for topic, times in ((Topics.LEVEL, timing.levels), (Topics.INLET_FLOW, timing.flows)):
                self.node.create_subscription(Float64, f"{namespace(tank)}/{topic}", reception_times(times, timing.sent),
                                              watch_qos())

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0.0:
                return
            self.executor.spin_once(timeout_sec=min(left, WATCH_SPIN))

    def flowing(self) -> int:
        """How many tanks have published a flow."""
        return sum(1 for t in self.timing.values() if t.flows)

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


# -- one fleet -------------------------------------------------------------------------------------

class StopRequested(Exception):
    """SIGINT or SIGTERM reached the fleet."""


def cpu_seconds(process) -> float:
    """User + system CPU time [s] of a psutil process (all its threads)."""
    times = process.cpu_times()
    return times.user + times.system


def distribution(values: Sequence[float]) -> dict:
    import numpy as np

    v = np.asarray(values, dtype=float)
    if v.size == 0:
        return {"n": 0, "min": None, "p50": None, "p99": None, "max": None}
    return {"n": int(v.size), "min": float(v.min()), "p50": float(np.percentile(v, 50)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


class Fleet:
    """The children of one fleet (see the module docstring)."""

    def __init__(self, args: argparse.Namespace, tanks: int, env: dict[str, str], logdir: Path) -> None:
        self.args, self.tanks = args, tanks
        self.stack = Stack(logdir, env, getattr(args, "child_env", None))
        processes = args.processes or default_processes(tanks)
        self.ranges = partition(tanks, processes) if args.nodes else []

    def start(self) -> None:
        nodes = ",".join(name for name, kinds in NODE_GROUPS.items() if set(kinds) <= set(self.args.nodes))
        for part in self.ranges:
            self.stack.spawn(f"fleet{self.tanks}_tanks{part.start}-{part[-1]}", [
                sys.executable, "-m", "tank_bringup_scripts.fleet", "--worker", f"{part.start}-{part[-1]}",
                "--mode", self.args.mode, "--nodes", nodes, "--executor", self.args.executor,
                "--log-level", self.args.log_level, *(["--parameter-services"] if self.args.parameter_services else [])])
        if self.args.live:
            start_live(self.stack, self.args, [f"/tank{i}" for i in range(1, self.tanks + 1)], [])

    def check(self, stop: dict) -> None:
        if stop["signal"] is not None:
            raise StopRequested(f"signal {signal.Signals(stop['signal']).name}")
        dead = self.stack.dead()
        if dead:
            raise RuntimeError("; ".join(f"child '{c.name}' died (exit code {c.process.returncode}):\n{c.tail()}"
                                         for c in dead))

    def processes(self):
        import psutil

        return [psutil.Process(c.process.pid) for c in self.stack.children]

    def stop(self) -> None:
        largest = max((len(r) for r in self.ranges), default=0)
        Stack.stop(self.stack.children, time.monotonic() + STOP_TIMEOUT + STOP_TIME_PER_TANK * largest)


def measure(args: argparse.Namespace, tanks: int, env: dict[str, str], logdir: Path, stop: dict) -> dict:
    """Start a fleet of ``tanks``, watch it over its steady window, stop it; the figures."""
    import psutil

    from tank_plant.model import load_tank_parameters

    T_s = load_tank_parameters().T_s
    watcher = Watcher(tanks, args.executor)
    fleet = Fleet(args, tanks, env, logdir)
    t0 = time.monotonic()
    try:
        fleet.start()
        deadline = t0 + args.timeout
        while watcher.flowing() < tanks:
            fleet.check(stop)
            if time.monotonic() > deadline:
                raise TimeoutError(f"only {watcher.flowing()} of {tanks} tanks published a flow within {args.timeout} s")
            watcher.spin(WATCH_SPIN)
        startup = time.monotonic() - t0
        settle_by, settle = time.monotonic() + SETTLE_TIMEOUT, None
        while settle is None and time.monotonic() < settle_by:
            fleet.check(stop)
            watcher.spin(DEADLINE_FRACTION * T_s)
            if settled(watcher.timing.values(), time.time(), T_s):
                settle = time.monotonic() - t0
        on_time = f"on time after {settle:.1f} s" if settle is not None else f"not yet on time {SETTLE_TIMEOUT:.0f} s later"
        print(f"fleet of {tanks}: every tank flowing after {startup:.1f} s, {on_time}; warm-up {args.warmup:.0f} s, "
              f"then {args.duration:.0f} s measured", flush=True)
        end_warmup = time.monotonic() + args.warmup
        while time.monotonic() < end_warmup:
            fleet.check(stop)
            watcher.spin(min(1.0, end_warmup - time.monotonic()))
        processes, own = fleet.processes(), psutil.Process()
        load_start, watcher_cpu_start = os.getloadavg()[0], cpu_seconds(own)
        cpu_start, start, wall_start = [cpu_seconds(p) for p in processes], time.time(), time.monotonic()
        while time.monotonic() < wall_start + args.duration:
            fleet.check(stop)
            watcher.spin(min(1.0, wall_start + args.duration - time.monotonic()))
        cpu_end, end, window = [cpu_seconds(p) for p in processes], time.time(), time.monotonic() - wall_start
        watcher_cpu, load_end = cpu_seconds(own) - watcher_cpu_start, os.getloadavg()[0]
        rss, watcher_rss = [p.memory_info().rss for p in processes], own.memory_info().rss
        watcher.spin(DEADLINE_FRACTION * T_s)  # the flows of the last samples of the window
        fleet.check(stop)
    finally:
        stop_start = time.monotonic()
        fleet.stop()
        stopped = time.monotonic() - stop_start
        watcher.close()
    results = {tank: judge_window(timing, start, end, T_s) for tank, timing in watcher.timing.items()}
    cpu = [b - a for a, b in zip(cpu_start, cpu_end)]
    samples = sum(r.samples for r in results.values())
    missed = sum(len(r.missed) for r in results.values())
    nominal_samples = tanks * window / T_s
    return {
        "tanks": tanks, "processes": len(fleet.ranges), "tanks_per_process": [len(r) for r in fleet.ranges],
        "nodes": list(args.nodes), "mode": args.mode, "executor": args.executor, "sample_time_s": T_s,
        "startup_s": startup, "settled_s": settle, "warmup_s": args.warmup, "duration_s": window,
        "samples": samples, "missed_samples": missed,
        "missed_per_tank": {namespace(t): len(r.missed) for t, r in results.items()},
        "missed_at": [{"tank": namespace(t), "window_s": round(w, 3), "what": what}
                      for t, r in results.items() for w, what in r.missed][:MISSED_LISTED],
        "latency_s": distribution([x for r in results.values() for x in r.latencies]),
        "flows_before_their_level": sum(r.overtaken for r in results.values()),
        # from the writer's publication to the watcher's reception, per topic
        "level_transit_s": distribution([x for t in watcher.timing.values() for x in t.transits(t.levels, start, end)]),
        "flow_transit_s": distribution([x for t in watcher.timing.values() for x in t.transits(t.flows, start, end)]),
        "cpu_s": sum(cpu), "cpu_cores": sum(cpu) / window, "cpu_cores_per_process": [c / window for c in cpu],
        "cpu_per_tank_sample_ms": 1e3 * sum(cpu) / nominal_samples,
        "rss_total_mb": sum(rss) / MEGABYTE, "rss_per_tank_mb": sum(rss) / MEGABYTE / tanks,
        "rss_per_process_mb": [r / MEGABYTE for r in rss],
        # the watcher's process (this one, every thread: its DDS readers of 2K topics and its
        # judging) over the same window; the machine's 1-min load at the window's start and end
        "watcher_cpu_cores": watcher_cpu / window, "watcher_rss_mb": watcher_rss / MEGABYTE,
        "cpu_per_tank_sample_with_watcher_ms": 1e3 * (sum(cpu) + watcher_cpu) / nominal_samples,
        "load_average": [load_start, load_end],
        # after the stop request: 0 = the child stopped by itself, -9 = killed (Fleet.stop)
        "stop_s": stopped, "children_exit_codes": [c.process.returncode for c in fleet.stack.children],
    }


def summary(run: dict) -> str:
    lat = run["latency_s"]
    latency = f"{lat['p50'] * 1e3:.1f} / {lat['p99'] * 1e3:.1f} ms" if lat["n"] else "-"
    return (f"fleet of {run['tanks']} ({run['mode']}, {run['processes']} processes, {run['executor']} executor): "
            f"{run['missed_samples']} of {run['samples']} samples missed in {run['duration_s']:.0f} s; "
            f"latency p50 / p99 {latency}; CPU {run['cpu_per_tank_sample_ms']:.2f} ms per tank-sample "
            f"({run['cpu_cores']:.2f} cores, the watcher {run['watcher_cpu_cores']:.2f}); RSS {run['rss_total_mb']:.0f} MB "
            f"({run['rss_per_tank_mb']:.1f} MB per tank, the watcher {run['watcher_rss_mb']:.0f} MB); "
            f"load {run['load_average'][0]:.1f} -> {run['load_average'][1]:.1f}")


def run_only(args: argparse.Namespace, tanks: int, env: dict[str, str], logdir: Path, stop: dict) -> None:
    """``--no-watch``: the nodes of the fleet until a signal."""
    fleet = Fleet(args, tanks, env, logdir)
    try:
        fleet.start()
        print(f"fleet of {tanks}: {len(fleet.ranges)} processes running {', '.join(args.nodes) or 'no nodes'}; "
              "SIGINT or SIGTERM stops them", flush=True)
        while True:
            fleet.check(stop)
            time.sleep(WATCH_SPIN)
    finally:
        fleet.stop()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleet", description=__doc__.splitlines()[0])
    parser.add_argument("--tanks", type=parse_tanks, default=[1], metavar="K[,K...]",
                        help="number of tanks, or a list of fleets to run one after the other (e.g. 20,50,100)")
    parser.add_argument("--mode", choices=MODES, default="nmpc")
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                        help="wall seconds of the steady window that is measured")
    parser.add_argument("--warmup", type=float, default=DEFAULT_WARMUP,
                        help="wall seconds from every tank's first flow to the window")
    parser.add_argument("--domain-id", type=int,
                        help=f"ROS_DOMAIN_ID (default: the environment's, else {DEFAULT_DOMAIN_ID})")
    parser.add_argument("--processes", type=int,
                        help="child processes the tanks are spread over (default: one per core, at most one per "
                             f"{TANKS_PER_PROCESS} tanks)")
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    parser.add_argument("--network-discovery", action="store_true",
                        help="discover peers on the network too (default: localhost only)")
    parser.add_argument("--nodes", type=parse_nodes, default=parse_nodes(ALL_NODES),
                        help="the nodes to run here: all (default), none, or a list of "
                             f"{', '.join(NODE_GROUPS)} (controllers with their reference publishers)")
    parser.add_argument("--no-watch", action="store_true", help="run the nodes only, until SIGINT or SIGTERM")
    parser.add_argument("--executor", choices=EXECUTORS, default="events",
                        help="executor of each child: rclpy's EventsExecutor (default) or SingleThreadedExecutor")
    parser.add_argument("--parameter-services", action="store_true",
                        help="give every node its parameter services, /rosout and type description service "
                             "(ros2 param set /tankN/controller mode lmpc), at the cost of start-up and shut-down time")
    parser.add_argument("--timeout", type=float, default=STARTUP_TIMEOUT,
                        help="wall seconds allowed until every tank has published a flow")
    parser.add_argument("--log-level", default="warn", help="ROS log level of the children's nodes")
    add_live_arguments(parser)
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # FIRST-LAST: run as one child of a fleet
    secure_links.add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.worker:
        return run_worker(args)
    if (args.processes is not None and args.processes < 1) or args.duration <= 0.0 or args.warmup < 0.0:
        parser.error("--processes must be >= 1, --duration > 0 and --warmup >= 0")
    env = stack_environment(args.domain_id, not args.network_discovery)
    clear_stale_domain(env)
    logdir = Path(tempfile.mkdtemp(prefix="tank_fleet_"))
    links = tunnel.start_from_arguments(parser, args, env, logdir)  # --keys: this host's TLS links
    env = env if links is None else links.enter(env)
    args.child_env = None if links is None else links.environment
    os.environ.update(env)  # the watcher joins the same domain
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    runs, code = [], 0
    try:
        for tanks in args.tanks:
            if args.no_watch:
                run_only(args, tanks, env, logdir, stop)
            else:
                runs.append(measure(args, tanks, env, logdir, stop))
                print(summary(runs[-1]), flush=True)
    except StopRequested as exc:
        print(f"fleet stopped: {exc}", file=sys.stderr, flush=True)
        code = 130 if stop["signal"] == signal.SIGINT else 143
    except (RuntimeError, TimeoutError) as exc:
        print(f"fleet failed: {exc}", file=sys.stderr, flush=True)
        code = 1
    finally:
        if links is not None:
            links.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"node logs: {logdir}", file=sys.stderr, flush=True)
    if runs:
        clean = [r["tanks"] for r in runs if r["missed_samples"] == 0]
        report = {"runs": runs, "largest_k_with_0_missed": max(clean) if clean else None,
                  "cpu_count": os.cpu_count()}
        if len(runs) > 1:
            print(f"largest K with 0 missed: {report['largest_k_with_0_missed']}", flush=True)
        if args.json:
            args.json.write_text(json.dumps(report, indent=2) + "\n")
    return code


if __name__ == "__main__":
    sys.exit(main())
