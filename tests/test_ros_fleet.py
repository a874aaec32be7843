"""The fleet command: several tanks' nodes composed per process, in real time, every
sample's flow on time as the test's own subscriber sees it; on one machine, and over three
simulated hosts (network namespaces on a bridge) with the plants on one, the estimators on
another and the controllers on the third.

On time: a flow on /tankN/inlet_flow received within T_s/2 after the sample's level on
/tankN/level, for every level in a window of WINDOW seconds of steady running; a level
that never came is a missed sample too (the fleet's own rule, ``fleet.judge_window``).

The two fleets run at the same time (a module fixture), each in its own ROS domain with its
own subscriber and its own window; each test judges its fleet's records.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from pathlib import Path

import psutil
import pytest

from support.limits import Q_MAX, Q_MIN, T_S
from support.netns import Hosts, cannot_make_netns
from support.processes import Echo, NodeProcess, network_environment, ros_environment, stop_all, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

WINDOW = 12.0  # wall seconds of steady running that are judged
WARMUP = 2.0  # wall seconds from every tank's first flow to the window
STARTUP = 60.0  # wall seconds allowed until every tank publishes flows


def _fleet(args: list[str], env: dict[str, str], log, prefix: list[str] = ()) -> NodeProcess:
    return NodeProcess([*prefix, sys.executable, "-m", "tank_bringup_scripts.fleet", *args], env, log, capture=True)


def _echo(tanks: int, env: dict[str, str], log) -> Echo:
    """The test's own subscriber (a process of its own, started after the network exists, so that
    its DDS participant knows every interface): every tank's levels and flows."""
    topics = [f"/tank{k}/{name}:std_msgs/msg/Float64" for k in range(1, tanks + 1) for name in ("level", "inlet_flow")]
    echo = Echo(topics, env, log)
    wait_for(echo.ready, 30, "the echo")
    return echo


def _receipts(echo: Echo, tank: int, name: str) -> list[tuple[float, float]]:
    """(receipt time [s] on CLOCK_MONOTONIC, value) of every message of /tankN/NAME: the plants
    sample on the steady clock, and the wall clock may be slewed: in one run, for minutes, the
    plants' 2 s samples came 2.010 s apart on the wall clock in every tank, so a 12 s window
    of wall time held only 5 of them)."""
    return [(m["monotonic"], m["data"]["data"]) for m in echo.messages(f"/tank{tank}/{name}")]


def _flowing(echo: Echo, tanks: int) -> bool:
    return all(_receipts(echo, k, "inlet_flow") for k in range(1, tanks + 1))


def _judge(echo: Echo, tanks: int, start: float, end: float) -> dict[int, list[str]]:
    """Per tank, what went wrong in [start, end), judged by the fleet's own rule
    (:func:`tank_bringup_scripts.fleet.judge_window`: a level without a flow within T_s/2
    after it, a level that never came), and flows out of bounds. Each missed sample is
    reported with the receipt times of the levels and flows around it."""
    from tank_bringup_scripts.fleet import TankTiming, judge_window

    problems = {}
    for k in range(1, tanks + 1):
        levels = [t for t, _ in _receipts(echo, k, "level")]
        flows = _receipts(echo, k, "inlet_flow")
        result = judge_window(TankTiming(levels, [t for t, _ in flows]), start, end, T_S)
        found = []
        for at, what in result.missed:
            near = start + at
            found.append(f"{what} at {at:.2f} s (levels at {[round(t - start, 3) for t in levels if abs(t - near) < 2 * T_S]}, "
                         f"flows at {[round(t - start, 3) for t, _ in flows if abs(t - near) < 2 * T_S]} s)")
        found += [f"flow {u} out of bounds" for _, u in flows if not Q_MIN <= u <= Q_MAX]
        if found:
            problems[k] = found
    return problems


def _workers(process: NodeProcess) -> list[psutil.Process]:
    """The fleet's children once they run the worker (exec'd: until then a forked child has
    neither the worker's command line nor its own session)."""
    out = []
    for child in psutil.Process(process.pid).children(recursive=True):
        try:
            if "--worker" in child.cmdline():
                out.append(child)
        except psutil.NoSuchProcess:
            pass
    return out


class FleetRun:
    """One fleet test's processes (its fleet commands and its subscriber) and what the test
    judges: the window of steady running (on CLOCK_MONOTONIC, the echo's receipt times) and
    the problems per tank in it."""

    tanks: int  # tanks of the run
    workers: int  # worker children of each of its fleet commands

    def __init__(self) -> None:
        self.echo: Echo | None = None
        self.fleets: dict[str, NodeProcess] = {}
        self.children: dict[str, list[psutil.Process]] = {}
        self.child_facts: list[tuple[str, bool]] = []  # each child's interpreter, and whether it leads its own group
        self.start = self.end = None
        self.problems: dict[int, list[str]] | None = None
        # the test's own measurement of the children over its window: CPU seconds per child at
        # its start and end, resident memory [bytes] per child at its end
        self.cpu_at: dict[str, list[float]] = {}
        self.rss_at_end: list[int] = []
        # and of the fleet commands' own processes (their watchers), likewise
        self.watcher_cpu_at: dict[str, list[float]] = {}
        self.watcher_rss_at_end: list[int] = []

    def measure(self, now: float) -> None:
        """Read the children's CPU times at the window's start and end, their RSS at its end."""
        children = [c for cs in self.children.values() for c in cs]
        watchers = [psutil.Process(f.pid) for f in self.fleets.values()]
        for edge, at in (("start", self.start), ("end", self.end)):
            if edge not in self.cpu_at and now >= at:
                self.cpu_at[edge] = [c.cpu_times().user + c.cpu_times().system for c in children]
                self.watcher_cpu_at[edge] = [w.cpu_times().user + w.cpu_times().system for w in watchers]
                if edge == "end":
                    self.rss_at_end = [c.memory_info().rss for c in children]
                    self.watcher_rss_at_end = [w.memory_info().rss for w in watchers]

    def alive(self) -> bool:
        return all(f.alive() for f in self.fleets.values())

    def processes(self) -> list[NodeProcess]:
        return list(self.fleets.values()) + ([self.echo] if self.echo is not None else [])

    def started(self) -> bool:
        """Each fleet command has its worker children (or one died)."""
        return all(len(_workers(f)) == self.workers for f in self.fleets.values()) or not self.alive()

    def judge(self) -> None:
        self.problems = _judge(self.echo, self.tanks, self.start, self.end)

    @contextlib.contextmanager
    def stopped_on_failure(self):
        """What the block started is stopped if it fails half-way."""
        try:
            yield
        except BaseException:
            stop_all(self.processes())
            raise


class OneMachine(FleetRun):
    """4 tanks in 2 processes (the fleet command, EventsExecutor), the fleet's own watcher on,
    ending by itself after its duration."""

    tanks, workers = 4, 2

    def __init__(self, env: dict[str, str], logdir: Path) -> None:
        super().__init__()
        logdir.mkdir(parents=True, exist_ok=True)
        self.report = logdir / "fleet.json"
        with self.stopped_on_failure():
            self.echo = _echo(self.tanks, env, logdir / "echo.log")
            self.fleets["fleet"] = _fleet(["--tanks", str(self.tanks), "--processes", str(self.workers), "--warmup",
                                           str(WARMUP), "--duration", str(WINDOW + T_S), "--json", str(self.report),
                                           "--domain-id", env["ROS_DOMAIN_ID"]], env, logdir / "fleet.log")

    def finish(self) -> None:
        fleet = self.fleets["fleet"]
        self.code = fleet.wait(60)
        stop_all(self.processes())
        self.judge()


#: The nodes each simulated host runs -> its address on the bridge.
HOSTS = {"plants": 1, "estimators": 2, "controllers": 3}
SUBNET = "10.214.{}.{}"
BRIDGE_ADDRESS = 254  # this side (the test's subscriber) on the bridge


class ThreeHosts(FleetRun):
    """Three network namespaces (the hosts) on a bridge with this side: the plants of 3 tanks
    on one, their estimators on another, their controllers on the third, each host a fleet
    command with --network-discovery (the others as static peers); the subscriber on this side
    of the bridge; SIGINT stops each host's fleet."""

    tanks, workers = 3, 1

    def __init__(self, env: dict[str, str], logdir: Path, hosts: Hosts) -> None:
        super().__init__()
        logdir.mkdir(parents=True, exist_ok=True)
        tag, x = os.getpid() % 10000, os.getpid() % 200 + 20
        bridge, netns = f"tfb{tag}", {name: f"tankfleet{tag}h{n}" for name, n in HOSTS.items()}
        veth = {name: f"tf{tag}h{n}" for name, n in HOSTS.items()}
        here = SUBNET.format(x, BRIDGE_ADDRESS)
        addresses = {name: SUBNET.format(x, n) for name, n in HOSTS.items()}
        hosts.bridge(bridge, here)
        for name in HOSTS:
            hosts.host(netns[name], veth[name], addresses[name], bridge=bridge)
        with self.stopped_on_failure():
            for name in HOSTS:
                peers = ";".join([here] + [a for n, a in addresses.items() if n != name])
                self.fleets[name] = _fleet(["--no-watch", "--network-discovery", "--tanks", str(self.tanks),
                                            "--processes", str(self.workers), "--nodes", name,
                                            "--domain-id", env["ROS_DOMAIN_ID"]],
                                           dict(env, ROS_STATIC_PEERS=peers), logdir / f"{name}.log",
                                           prefix=hosts.exec_prefix(netns[name]))
            self.echo = _echo(self.tanks, network_environment(env, addresses.values()), logdir / "echo.log")

    def finish(self) -> None:
        self.ranges = {name: cs[0].environ()["ROS_AUTOMATIC_DISCOVERY_RANGE"] for name, cs in self.children.items()}
        stop_all(list(self.fleets.values()), timeout=15)
        self.codes = {name: f.process.returncode for name, f in self.fleets.items()}
        stop_all(self.processes())
        self.judge()


def _watch(runs: list[FleetRun]) -> None:
    """Each run's window: from WARMUP after every tank of it has its first flow, WINDOW long
    (the run's fleets alive all along); returns when every window is over."""
    deadline = time.monotonic() + STARTUP
    while any(r.start is None for r in runs):
        for r in runs:
            assert r.alive(), f"{type(r).__name__}: the fleet died during start-up"
            if r.start is None and _flowing(r.echo, r.tanks):
                r.start = time.monotonic() + WARMUP
                r.end = r.start + WINDOW
        assert time.monotonic() < deadline, f"timed out after {STARTUP} s waiting for every tank's first flow"
        time.sleep(0.02)
    while any(time.monotonic() <= r.end + T_S / 2 for r in runs):
        for r in runs:
            if time.monotonic() <= r.end + T_S / 2:
                assert r.alive(), f"{type(r).__name__}: the fleet died during the window"
                r.measure(time.monotonic())
        time.sleep(0.02)


@pytest.fixture(scope="module")
def fleet_runs(tmp_path_factory):
    """The one-machine fleet and (where this process can make network namespaces) the
    three-host fleet, run at the same time: {"one machine": OneMachine, "three hosts": ThreeHosts}."""
    base = tmp_path_factory.mktemp("fleets")
    with contextlib.ExitStack() as cleanup:  # on leaving: the processes stopped, then the hosts removed
        hosts = None if cannot_make_netns() else cleanup.enter_context(Hosts())
        runs: dict[str, FleetRun] = {}
        cleanup.callback(lambda: stop_all([p for r in runs.values() for p in r.processes()], timeout=15))
        runs["one machine"] = OneMachine(ros_environment(), base / "one_machine")
        if hosts is not None:
            runs["three hosts"] = ThreeHosts(ros_environment(), base / "three_hosts", hosts)
        wait_for(lambda: all(r.started() for r in runs.values()), 30, "each fleet command's children")
        for r in runs.values():
            r.children = {name: _workers(f) for name, f in r.fleets.items()}
            r.child_facts = [(c.cmdline()[0], os.getpgid(c.pid) == c.pid) for cs in r.children.values() for c in cs]
        _watch(list(runs.values()))
        for r in runs.values():
            r.finish()
        yield runs


def _orphans(run: FleetRun) -> list[psutil.Process]:
    return [c for cs in run.children.values() for c in cs if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]


def test_fleet_judges_each_sample():
    """The fleet's own count: a flow later than T_s/2, a level without a flow and a level that
    never came are each one missed sample; samples before the window do not count."""
    from tank_bringup_scripts.fleet import TankTiming, judge_window

    levels = [-T_S, 0.0, T_S, 2 * T_S, 4 * T_S, 5 * T_S]  # the level of 3*T_s never came
    flows = [-T_S + 1.5, 0.01, T_S + 0.6 * T_S, 2 * T_S + 0.02, 4 * T_S + 0.03]  # 5*T_s: no flow
    result = judge_window(TankTiming(levels, flows), 0.0, 6 * T_S, T_S)
    assert result.samples == 6
    assert [round(w / T_S, 6) for w, _ in result.missed] == [1.0, 3.0, 5.0], result.missed
    assert sorted(round(x, 6) for x in result.latencies) == sorted(round(x, 6) for x in (0.01, 0.6 * T_S, 0.02, 0.03))


def test_fleet_judges_a_flow_that_overtook_its_level():
    """A level can reach the watcher after the flow computed from it (over TCP, on the plants'
    host, a level took up to 21 ms while the loop over three hosts took 5 ms): that flow is the
    sample's, on time, not the next sample's flow T_s later; a late flow stays missed. Without
    source timestamps the levels' reception times anchor the flows, as before."""
    from tank_bringup_scripts.fleet import TankTiming, judge_window

    levels = [0.0, T_S + 0.021, 2 * T_S]  # published at 0, T_s, 2 T_s; the second received 21 ms late
    flows = [0.005, T_S + 0.005, 2 * T_S + 0.6 * T_S]  # the third sample's flow late
    sent = {0.0: 0.0, T_S + 0.021: T_S, 2 * T_S: 2 * T_S} | {f: f - 0.001 for f in flows}
    result = judge_window(TankTiming(levels, flows, sent), 0.0, 3 * T_S, T_S)
    assert [round(w / T_S, 6) for w, _ in result.missed] == [2.0], result.missed
    assert "the level 0.000 s in transit" in result.missed[0][1]
    assert result.overtaken == 1
    assert sorted(round(x, 6) for x in result.latencies) == sorted(round(x, 6) for x in (0.005, -0.016, 0.6 * T_S))
    by_reception = judge_window(TankTiming(levels, flows), 0.0, 3 * T_S, T_S)
    assert [round(w, 6) for w, _ in by_reception.missed] == [round(T_S + 0.021, 6), 2 * T_S], by_reception.missed


@pytest.mark.parametrize("parameter_services", [False, True], ids=["lean", "parameter services"])
def test_fleet_lifecycle_nodes_are_active_and_lean_without_lifecycle_services(parameter_services):
    """The fleet's estimators and controllers start active (autostart); lean, they have no
    lifecycle services (5 per node; rcl makes the transition-event publisher in any case),
    with parameter services they have them (``ros2 lifecycle`` on a fleet)."""
    import rclpy
    from rclpy.context import Context

    from tank_bringup_scripts.fleet import node_factories

    context = Context()
    rclpy.init(context=context, domain_id=int(ros_environment()["ROS_DOMAIN_ID"]))
    nodes = []
    try:
        for factory in node_factories([1], ("estimator", "controller"), "nmpc", parameter_services):
            nodes.append(factory(context=context))
        for node in nodes:
            services = {s.srv_name.rsplit("/", 1)[-1] for s in node.services}
            publishers = {name for name, _ in node.get_publisher_names_and_types_by_node(node.get_name(),
                                                                                        node.get_namespace())}
            assert node.lifecycle_state() == "active", node.get_name()
            lifecycle = {"change_state", "get_state", "get_available_states", "get_available_transitions",
                         "get_transition_graph"}
            assert f"{node.get_fully_qualified_name()}/transition_event" in publishers
            if parameter_services:
                assert lifecycle <= services, services
            else:
                assert services == set(), services
    finally:
        for node in nodes:
            node.destroy_node()
        context.try_shutdown()


def test_fleet_on_one_machine(fleet_runs):
    """4 tanks in 2 processes: every flow of 12 s of steady running on time as the test's own
    subscriber sees it and as the fleet's watcher reports; the fleet ends by itself after its
    duration, its children with it."""
    run = fleet_runs["one machine"]
    assert [python for python, _ in run.child_facts] == [sys.executable] * 2
    assert all(own_group for _, own_group in run.child_facts), "each child in its own process group"
    assert run.code == 0, run.fleets["fleet"].output()[-3000:]
    assert not _orphans(run), "orphaned children"
    assert not run.problems, run.problems
    report = json.loads(run.report.read_text())["runs"][0]
    tanks = run.tanks
    assert report["tanks"] == tanks and report["processes"] == 2 and report["tanks_per_process"] == [2, 2]
    assert report["missed_samples"] == 0, report["missed_per_tank"]
    assert report["samples"] >= tanks * int(WINDOW / T_S)
    assert report["latency_s"]["p99"] < T_S / 2
    # The fleet's CPU and memory figures against the test's own psutil readings of the same
    # children over its own window of the same steady running (the two windows are WINDOW and
    # WINDOW + T_s long, seconds apart): CPU per second of the children within a factor of 1.5,
    # RSS within 25 %, and the per-tank figures the totals divided as documented.
    mine = {"cpu_cores": sum(b - a for a, b in zip(run.cpu_at["start"], run.cpu_at["end"])) / WINDOW,
            "rss_total_mb": sum(run.rss_at_end) / 2 ** 20}
    theirs = {"cpu_cores": report["cpu_s"] / report["duration_s"], "rss_total_mb": report["rss_total_mb"]}
    print(f"fleet figures {theirs}, the test's own {mine}")
    assert mine["cpu_cores"] / 1.5 <= theirs["cpu_cores"] <= 1.5 * mine["cpu_cores"], (theirs, mine)
    assert theirs["rss_total_mb"] == pytest.approx(mine["rss_total_mb"], rel=0.25), (theirs, mine)
    assert report["cpu_per_tank_sample_ms"] == pytest.approx(1e3 * report["cpu_s"] / (tanks * report["duration_s"] / T_S))
    assert report["rss_per_tank_mb"] == pytest.approx(report["rss_total_mb"] / tanks)
    assert sorted(report["rss_per_process_mb"]) == pytest.approx(sorted(r / 2 ** 20 for r in run.rss_at_end), rel=0.25)
    assert report["children_exit_codes"] == [0, 0], "the children stopped by themselves on SIGINT"
    # The watcher's own process (the fleet command) likewise: its CPU per second within 50 %
    # (plus 0.03 cores: 4 tanks cost it little), its RSS within 25 %, and the cost with it.
    watcher = sum(b - a for a, b in zip(run.watcher_cpu_at["start"], run.watcher_cpu_at["end"])) / WINDOW
    assert abs(report["watcher_cpu_cores"] - watcher) <= 0.5 * watcher + 0.03, (report["watcher_cpu_cores"], watcher)
    assert report["watcher_rss_mb"] == pytest.approx(sum(run.watcher_rss_at_end) / 2 ** 20, rel=0.25)
    assert report["cpu_per_tank_sample_with_watcher_ms"] == pytest.approx(
        1e3 * (report["cpu_s"] + report["watcher_cpu_cores"] * report["duration_s"]) / (tanks * report["duration_s"] / T_S))
    assert len(report["load_average"]) == 2 and min(report["load_average"]) >= 0.0
    print(f"fleet of {tanks}: latency p50 {report['latency_s']['p50'] * 1e3:.1f} ms, p99 "
          f"{report['latency_s']['p99'] * 1e3:.1f} ms, CPU {report['cpu_per_tank_sample_ms']:.1f} ms per tank-sample, "
          f"RSS {report['rss_per_tank_mb']:.0f} MB per tank")


@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
def test_fleet_over_three_hosts(fleet_runs):
    """The plants, estimators and controllers of 3 tanks on three hosts: every flow of 12 s of
    steady running on time as the subscriber on this side of the bridge sees it; each host's
    fleet discovers over the subnet and stops with its children on SIGINT."""
    run = fleet_runs["three hosts"]
    assert set(run.ranges.values()) == {"SUBNET"}, run.ranges
    assert set(run.codes.values()) == {130}, {n: (c, run.fleets[n].output()[-2000:]) for n, c in run.codes.items()}
    assert not _orphans(run), _orphans(run)
    assert not run.problems, run.problems
