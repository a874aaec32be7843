"""The loop's latency across two hosts, over the TLS mode beside plain UDP, in the same run:
the plant (and the observer) on this host, the estimator, the controller and the reference
publisher on another (a network namespace joined by a veth pair, its own /dev/shm), so that
every sample's level and flow cross the link once each way. Latency publication to
publication by the DDS source timestamps, as :func:`bench.ros_bench.realtime_loop`.

``python -m bench.tls_bench`` runs it alone and prints the JSON (each transport in a process
of its own: Fast DDS reads its profile once per process); :func:`run` stores it under
``results['ros']['tls_loop']``. Needs root (the namespace) and stunnel; without them the
result says why it was not measured.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.ros_support import (
    DOMAIN_BASE, LATENCY_SAMPLE_TIME, NODE_MODULES, Observer, distribution, params_file, stop_nodes)
from tank_bringup_scripts.latency import judge_latencies

#: Wall seconds measured per transport, after WARMUP.
DURATION, WARMUP = 30.0, 8.0
DOMAIN = DOMAIN_BASE + 20
NAMESPACE, VETH = "tankbenchtls", "tbtls"
HERE, THERE = "10.216.0.1", "10.216.0.2"
#: This host's and the other host's --tls-port.
PORT_HERE, PORT_THERE = 18400, 18500
REMOTE_NODES = ("reference_publisher", "estimator", "controller")
IP_TIMEOUT = 10


def cannot_measure() -> str:
    """Why the TLS loop cannot be measured here, or ""."""
    if os.geteuid() != 0:
        return "needs root (a network namespace)"
    if shutil.which("ip") is None:
        return "needs iproute2"
    if not (shutil.which("stunnel4") or shutil.which("stunnel")):
        return "needs stunnel (apt-get install stunnel4)"
    return ""


def _ip(*args: str, check: bool = True) -> None:
    subprocess.run(["ip", *args], check=check, capture_output=True, timeout=IP_TIMEOUT)


@contextlib.contextmanager
def other_host():
    """The namespace and its veth pair, removed on leaving."""
    _ip("netns", "add", NAMESPACE)
    try:
        _ip("link", "add", VETH + "a", "type", "veth", "peer", "name", VETH + "b")
        _ip("addr", "add", f"{HERE}/24", "dev", VETH + "a")
        _ip("link", "set", VETH + "a", "up")
        _ip("link", "set", VETH + "b", "netns", NAMESPACE)
        _ip("-n", NAMESPACE, "addr", "add", f"{THERE}/24", "dev", VETH + "b")
        _ip("-n", NAMESPACE, "link", "set", VETH + "b", "up")
        _ip("-n", NAMESPACE, "link", "set", "lo", "up")
        yield
    finally:
        _ip("link", "del", VETH + "a", check=False)
        _ip("netns", "del", NAMESPACE, check=False)


def _there(argv: list[str]) -> list[str]:
    """``argv`` on the other host, with a /dev/shm of its own."""
    return ["ip", "netns", "exec", NAMESPACE, "unshare", "--mount", "sh", "-c",
            'mount -t tmpfs tmpfs /dev/shm && exec "$@"', "sh", *argv]


@contextlib.contextmanager
def _environment(env: dict[str, str]):
    """os.environ is ``env`` inside the block (the observer's participant reads it)."""
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _loop(here, there, work: Path) -> dict:
    """One loop: ``here(slot)`` and ``there(slot)`` are the environments of the processes of
    this host (slot 0: the observer, through os.environ while it starts; 1: the plant) and of
    the other host (1, 2, 3: the reference publisher, the estimator, the controller)."""
    params = ["--params-file", str(params_file(work, LATENCY_SAMPLE_TIME))]
    processes = []
    with _environment(here(0)):
        observer = Observer(DOMAIN, ["/tank"])
    try:
        for slot, name in enumerate(REMOTE_NODES, start=1):
            processes.append(subprocess.Popen(
                _there([sys.executable, "-m", NODE_MODULES[name], "--ros-args", *params]), env=there(slot),
                stdout=open(work / f"{name}.log", "w"), stderr=subprocess.STDOUT, start_new_session=True))
        processes.append(subprocess.Popen([sys.executable, "-m", NODE_MODULES["plant"], "--ros-args", *params],
                                          env=here(1), stdout=open(work / "plant.log", "w"),
                                          stderr=subprocess.STDOUT, start_new_session=True))
        observer.spin_for(WARMUP)
        observer.clear()
        observer.spin_for(DURATION)
        window_end = time.time()
        observer.spin_for(LATENCY_SAMPLE_TIME)
    finally:
        stop_nodes(processes)
        observer.close()
    published = observer.published["/tank"]
    levels = [t for t in published["level"] if t <= window_end]
    deadline = LATENCY_SAMPLE_TIME / 2
    latencies, missed = judge_latencies(levels, published["inlet_flow"], deadline, deadline)
    return {"samples": len(levels), "missed_deadlines": len(missed), "latency_s": distribution(latencies)}


def measure(transport: str, work: Path) -> dict:
    """One loop, ``udp`` or ``tls``, between this host and the other (which must exist). Fast
    DDS reads its profile once per process: each transport needs a process of its own."""
    from tank_bringup_scripts import keys
    from tank_bringup_scripts.run import stack_environment
    from tank_bringup_scripts.secure_links import Host, Plan
    from tank_bringup_scripts.tunnel import open_links

    base = stack_environment(DOMAIN, False)
    work.mkdir(parents=True, exist_ok=True)
    if transport == "udp":
        udp = base | {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
        udp_here, udp_there = udp | {"ROS_STATIC_PEERS": THERE}, udp | {"ROS_STATIC_PEERS": HERE}
        return _loop(lambda _slot: udp_here, lambda _slot: udp_there, work)
    authority = keys.new_authority()
    dirs = {}
    for name, address in (("here", HERE), ("there", THERE)):
        key, cert = keys.issue_host_certificate(authority, name, [address])
        dirs[name] = work / "keys" / name
        keys.write_key_directory(dirs[name], authority.certificate, key, cert)
    links_here = open_links(Plan(PORT_HERE, (Host(THERE, PORT_THERE),)), dirs["here"], None, base, work)
    try:
        links_there = open_links(Plan(PORT_THERE, (Host(HERE, PORT_HERE),)), dirs["there"], None, base,
                                 work / "there", prefix=["ip", "netns", "exec", NAMESPACE])
        try:
            return _loop(links_here.environment, links_there.environment, work)
        finally:
            links_there.close()
    finally:
        links_here.close()


def tls_loop(work: Path) -> dict:
    """The loop over plain UDP, then over the TLS mode, between this host and the other, each
    in a process of its own (``python -m bench.tls_bench --one TRANSPORT DIR``)."""
    reason = cannot_measure()
    if reason:
        return {"measured": False, "reason": reason}
    out = {"measured": True, "sample_time_s": LATENCY_SAMPLE_TIME, "duration_s": DURATION}
    with other_host():
        for transport in ("udp", "tls"):
            done = subprocess.run([sys.executable, "-m", "bench.tls_bench", "--one", transport, str(work / transport)],
                                  capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"the {transport} loop failed:\n{done.stderr[-3000:]}")
            out[transport] = json.loads(done.stdout.splitlines()[-1])
    return out


def markdown_lines(tls: dict) -> list[str]:
    """The two loops side by side (times in ms)."""
    if not tls.get("measured"):
        return ["## Loop across two hosts: TLS mode and plain UDP", "", f"Not measured: {tls.get('reason')}.", ""]

    def row(name: str, loop: dict) -> str:
        d = loop["latency_s"]
        figures = f"{d['median'] * 1e3:.2f} / {d['p99'] * 1e3:.2f} / {d['max'] * 1e3:.2f}" if d["n"] else "-"
        return f"| {name} | {loop['samples']} | {loop['missed_deadlines']} | {figures} |"

    return ["## Loop across two hosts: TLS mode and plain UDP", "",
            f"The plant on one host, the estimator and the controller on another (a network namespace), "
            f"T_s = {tls['sample_time_s']} s, {tls['duration_s']:.0f} s each, in the same run; latency from the "
            "level's publication to the flow's (DDS source timestamps):", "",
            "| transport | samples | missed | latency median / p99 / max [ms] |", "|---|---|---|---|",
            row("plain UDP (--network-discovery)", tls["udp"]), row("TLS mode (--peers/--keys)", tls["tls"]), ""]


def run(results: dict) -> None:
    with tempfile.TemporaryDirectory(prefix="tank_bench_tls_") as tmp:
        results.setdefault("ros", {})["tls_loop"] = tls_loop(Path(tmp))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--one"]:
        print(json.dumps(measure(sys.argv[2], Path(sys.argv[3]))))
    else:
        figures: dict = {}
        run(figures)
        print(json.dumps(figures, indent=2))
