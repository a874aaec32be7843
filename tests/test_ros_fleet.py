"""The fleet command: several tanks' nodes composed per process, in real time, every
sample's flow on time as the test's own subscriber sees it; on one machine, and over three
simulated hosts (network namespaces on a bridge) with the plants on one, the estimators on
another and the controllers on the third.

On time: a flow on /tankN/inlet_flow received within T_s/2 after the sample's level on
/tankN/level, for every level in a window of WINDOW seconds of steady running; a level
that never came (a gap of more than 1.5 T_s) is a missed sample too.
"""
from __future__ import annotations

import json
import os
import sys
import time

import psutil
import pytest

from support.limits import Q_MAX, Q_MIN, T_S
from support.netns import Hosts, cannot_make_netns
from support.processes import Echo, NodeProcess, stop_all, wait_for

pytestmark = pytest.mark.ros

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
    """Per tank, what went wrong in [start, end): levels without a flow within T_s/2 after
    them, gaps between levels, fewer levels than samples in the window, flows out of bounds."""
    problems = {}
    for k in range(1, tanks + 1):
        levels = [t for t, _ in _receipts(echo, k, "level") if start <= t < end]
        flows = _receipts(echo, k, "inlet_flow")
        found = [f"no flow within T_s/2 of the level at {t - start:.2f} s" for t in levels
                 if not any(t < f <= t + T_S / 2 for f, _ in flows)]
        found += [f"gap of {b - a:.2f} s between levels" for a, b in zip(levels, levels[1:]) if b - a > 1.5 * T_S]
        if len(levels) < int(WINDOW / T_S):
            found.append(f"{len(levels)} levels in {WINDOW} s")
        found += [f"flow {u} out of bounds" for _, u in flows if not Q_MIN <= u <= Q_MAX]
        if found:
            problems[k] = found
    return problems


def _watch(echo: Echo, tanks: int, alive) -> tuple[float, float]:
    """Wait for every tank's flows, the warm-up and the window (the fleet alive all along): the
    window, on CLOCK_MONOTONIC (the echo's receipt times)."""
    wait_for(lambda: _flowing(echo, tanks) or not alive(), STARTUP, "every tank's first flow")
    assert alive(), "the fleet died during start-up"
    start = time.monotonic() + WARMUP
    end = start + WINDOW
    wait_for(lambda: time.monotonic() > end + T_S / 2 or not alive(), WARMUP + WINDOW + T_S, "the end of the window")
    assert alive(), "the fleet died during the window"
    return start, end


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


def test_fleet_on_one_machine(ros_env, tmp_path):
    """4 tanks in 2 processes (the fleet command, EventsExecutor): every flow of 12 s of steady
    running on time as the test's own subscriber sees it and as the fleet's watcher reports; the
    fleet ends by itself after its duration, its children with it."""
    tanks, report = 4, tmp_path / "fleet.json"
    echo = _echo(tanks, ros_env, tmp_path / "echo.log")
    fleet = None
    try:
        fleet = _fleet(["--tanks", str(tanks), "--processes", "2", "--warmup", str(WARMUP),
                        "--duration", str(WINDOW + T_S), "--json", str(report),
                        "--domain-id", ros_env["ROS_DOMAIN_ID"]], ros_env, tmp_path / "fleet.log")
        wait_for(lambda: len(_workers(fleet)) == 2 or not fleet.alive(), 30, "the fleet's two children")
        children = _workers(fleet)
        assert [c.cmdline()[0] for c in children] == [sys.executable] * 2
        assert all(os.getpgid(c.pid) == c.pid for c in children), "each child in its own process group"
        start, end = _watch(echo, tanks, fleet.alive)
        assert fleet.wait(60) == 0, fleet.output()[-3000:]
    finally:
        stop_all([echo] + ([fleet] if fleet is not None else []))
    assert not [c for c in children if c.is_running() and c.status() != psutil.STATUS_ZOMBIE], "orphaned children"
    problems = _judge(echo, tanks, start, end)
    assert not problems, problems
    run = json.loads(report.read_text())["runs"][0]
    assert run["tanks"] == tanks and run["processes"] == 2 and run["tanks_per_process"] == [2, 2]
    assert run["missed_samples"] == 0, run["missed_per_tank"]
    assert run["samples"] >= tanks * int(WINDOW / T_S)
    assert run["latency_s"]["p99"] < T_S / 2
    assert run["cpu_per_tank_sample_ms"] > 0 and run["rss_per_tank_mb"] > 0
    assert run["children_exit_codes"] == [0, 0], "the children stopped by themselves on SIGINT"
    print(f"fleet of {tanks}: latency p50 {run['latency_s']['p50'] * 1e3:.1f} ms, p99 "
          f"{run['latency_s']['p99'] * 1e3:.1f} ms, CPU {run['cpu_per_tank_sample_ms']:.1f} ms per tank-sample, "
          f"RSS {run['rss_per_tank_mb']:.0f} MB per tank")


# -- three hosts -------------------------------------------------------------------------------

HOSTS = {"plants": 1, "estimators": 2, "controllers": 3}  # the nodes each host runs -> its address
SUBNET = "10.214.{}.{}"
BRIDGE_ADDRESS = 254  # this side (the test's subscriber) on the bridge


@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
def test_fleet_over_three_hosts(ros_env, tmp_path):
    """Three network namespaces (the hosts) on a bridge with this side: the plants of 3 tanks on
    one, their estimators on another, their controllers on the third, each host a fleet command
    with --network-discovery (the others as static peers); every flow of 12 s of steady running
    on time as the test's subscriber on this side of the bridge sees it; SIGINT stops each host's
    fleet with its children."""
    tanks, tag = 3, os.getpid() % 10000
    x = os.getpid() % 200 + 20
    bridge, netns = f"tfb{tag}", {name: f"tankfleet{tag}h{n}" for name, n in HOSTS.items()}
    veth = {name: f"tf{tag}h{n}" for name, n in HOSTS.items()}
    here = SUBNET.format(x, BRIDGE_ADDRESS)
    addresses = {name: SUBNET.format(x, n) for name, n in HOSTS.items()}
    fleets, echo = {}, None
    with Hosts() as hosts:
        hosts.bridge(bridge, here)
        for name in HOSTS:
            hosts.host(netns[name], veth[name], addresses[name], bridge=bridge)
        try:
            for name in HOSTS:
                peers = ";".join([here] + [a for n, a in addresses.items() if n != name])
                env = dict(ros_env, ROS_STATIC_PEERS=peers)
                fleets[name] = _fleet(["--no-watch", "--network-discovery", "--tanks", str(tanks), "--processes", "1",
                                       "--nodes", name, "--domain-id", ros_env["ROS_DOMAIN_ID"]], env,
                                      tmp_path / f"{name}.log", prefix=hosts.exec_prefix(netns[name]))
            echo = _echo(tanks, dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
                                     ROS_STATIC_PEERS=";".join(addresses.values())), tmp_path / "echo.log")
            wait_for(lambda: all(len(_workers(f)) == 1 for f in fleets.values()) or
                     not all(f.alive() for f in fleets.values()), 30, "each host's fleet child")
            children = {name: _workers(f) for name, f in fleets.items()}
            start, end = _watch(echo, tanks, lambda: all(f.alive() for f in fleets.values()))
            for name, f in fleets.items():
                environ = children[name][0].environ()
                assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET", name
            stop_all(list(fleets.values()), timeout=15)
            codes = {name: f.process.returncode for name, f in fleets.items()}
            assert set(codes.values()) == {130}, {n: (c, fleets[n].output()[-2000:]) for n, c in codes.items()}
            orphans = [c for cs in children.values() for c in cs if c.is_running() and c.status() != psutil.STATUS_ZOMBIE]
            assert not orphans, orphans
            problems = _judge(echo, tanks, start, end)
            assert not problems, problems
        finally:
            stop_all(list(fleets.values()) + ([echo] if echo is not None else []))
