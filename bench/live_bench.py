"""The live server's cost (``make bench``, ``python -m bench.live_bench``): the real-time loop's
latency p99 with the live server and three WebSocket clients attached against without, in the
same run (the stack keeps running, the server and the clients come in the second window), and
the live process's CPU at T_s = 2 s for one tank and for the 100-tank fleet."""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

from bench.ros_bench import (
    DOMAIN_BASE, FLEET_RSS_TANKS, LATENCY_SAMPLE_TIME, NODE_MODULES, Observer, _distribution, _env, _params_file,
    _start, _stop,
)
from tank_bringup_scripts.latency import judge_latencies

#: Wall seconds of each latency window (without, then with the server and its clients).
WINDOW = 40.0
CLIENTS = 3
#: Wall seconds over which the live process's CPU is taken, after its warm-up.
CPU_WINDOW = 60.0
CPU_WARMUP = 10.0
FLEET_STARTUP = 600.0
#: The target of issue 20: the server may add at most this to the latency p99 [s].
LATENCY_EXTRA_TARGET = 0.5e-3
DOMAIN = DOMAIN_BASE + 20


class Clients:
    """``n`` WebSocket clients, each subscribed to every channel and reading everything."""

    def __init__(self, url: str, n: int) -> None:
        from websockets.sync.client import connect

        self.counts = [0] * n
        self.sockets = []
        deadline = time.monotonic() + 60.0
        for _ in range(n):
            while True:
                try:
                    self.sockets.append(connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None))
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
        self.threads = [threading.Thread(target=self._read, args=(i,), daemon=True) for i in range(n)]
        for t in self.threads:
            t.start()

    def _read(self, i: int) -> None:
        ws = self.sockets[i]
        try:
            for frame in ws:
                if isinstance(frame, str):
                    message = json.loads(frame)
                    if message["op"] == "advertise":
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in message["channels"]]}))
                else:
                    self.counts[i] += 1
        except Exception:  # noqa: BLE001 - the socket closed
            pass

    def close(self) -> None:
        for ws in self.sockets:
            ws.close()


def _live(env: dict, work: Path, port: int, namespaces: list[str], params: list[str], name: str) -> subprocess.Popen:
    """The live node (``--namespace NAMESPACES --port PORT``) as ``python -m`` child, its log ``work/NAME.log``."""
    return subprocess.Popen([sys.executable, "-m", "tank_bringup_scripts.live", "--namespace", *namespaces, "--port",
                             str(port), "--ros-args", *params], env=env, stdout=open(work / f"{name}.log", "w"),
                            stderr=subprocess.STDOUT, start_new_session=True)


def _cpu(process: psutil.Process, seconds: float) -> float:
    """The process's CPU (all threads) over ``seconds`` of wall time, in percent of one core."""
    before, start = process.cpu_times(), time.monotonic()
    time.sleep(seconds)
    after, wall = process.cpu_times(), time.monotonic() - start
    return 100.0 * ((after.user + after.system) - (before.user + before.system)) / wall


def latency_with_and_without(work: Path) -> dict:
    env = _env(DOMAIN)
    params = ["--params-file", str(_params_file(work, LATENCY_SAMPLE_TIME))]
    observer = Observer(DOMAIN, ["/tank"])
    processes = {name: _start(module, params, env, work / f"{name}.log") for name, module in NODE_MODULES.items()}
    live = clients = None
    windows = {}
    try:
        observer.spin_for(5.0)
        for label in ("without", "with"):
            if label == "with":
                live = _live(env, work, 18765, ["/tank"], params, "live")
                clients = Clients("ws://127.0.0.1:18765", CLIENTS)
                observer.spin_for(3.0)
            observer.clear()
            observer.spin_for(WINDOW)
            end = time.time()
            observer.spin_for(LATENCY_SAMPLE_TIME)
            published = observer.published["/tank"]
            levels = [t for t in published["level"] if t <= end]
            deadline = LATENCY_SAMPLE_TIME / 2
            latencies, missed = judge_latencies(levels, published["inlet_flow"], deadline, deadline)
            windows[label] = {"samples": len(levels), "missed": len(missed), "latency_s": _distribution(latencies)}
        windows["client_messages"] = list(clients.counts)
    finally:
        if clients is not None:
            clients.close()
        _stop([*processes.values(), *([live] if live is not None else [])])
        observer.close()
    windows["sample_time_s"] = LATENCY_SAMPLE_TIME
    windows["extra_p99_s"] = windows["with"]["latency_s"]["p99"] - windows["without"]["latency_s"]["p99"]
    return windows


def cpu_one_tank(work: Path) -> dict:
    """The live process's CPU with one tank at T_s = 2 s and three clients."""
    env = _env(DOMAIN + 1)
    params = ["--params-file", str(_params_file(work, 2.0))]
    processes = {name: _start(module, params, env, work / f"cpu_{name}.log") for name, module in NODE_MODULES.items()}
    live = _live(env, work, 18767, ["/tank"], params, "cpu_live")
    clients = None
    try:
        clients = Clients("ws://127.0.0.1:18767", CLIENTS)
        time.sleep(CPU_WARMUP)
        cpu = _cpu(psutil.Process(live.pid), CPU_WINDOW)
    finally:
        if clients is not None:
            clients.close()
        _stop([*processes.values(), live])
    return {"tanks": 1, "sample_time_s": 2.0, "clients": CLIENTS, "cpu_percent": cpu,
            "client_messages": list(clients.counts)}


def cpu_fleet(work: Path, tanks: int = FLEET_RSS_TANKS) -> dict:
    """The live process's CPU with the fleet's ``tanks`` tanks in real time (T_s = 2 s), three clients."""
    env = _env(DOMAIN + 2)
    fleet = subprocess.Popen([sys.executable, "-m", "tank_bringup_scripts.fleet", "--tanks", str(tanks), "--no-watch",
                              "--live", "18769", "--domain-id", str(DOMAIN + 2)], env=env,
                             stdout=open(work / "fleet.log", "w"), stderr=subprocess.STDOUT, start_new_session=True)
    clients = None
    try:
        clients = Clients("ws://127.0.0.1:18769", CLIENTS)
        deadline = time.monotonic() + FLEET_STARTUP
        while min(clients.counts) < tanks * 10 and time.monotonic() < deadline:  # every tank's samples flowing
            time.sleep(1.0)
        time.sleep(CPU_WARMUP)
        live = next(p for p in psutil.Process(fleet.pid).children(recursive=True)
                    if "tank_bringup_scripts.live" in " ".join(p.cmdline()))
        cpu = _cpu(live, CPU_WINDOW)
        rss = live.memory_info().rss / 2**20
    finally:
        if clients is not None:
            clients.close()
        _stop([fleet])
    return {"tanks": tanks, "sample_time_s": 2.0, "clients": CLIENTS, "cpu_percent": cpu, "rss_mb": rss}


def run(results: dict | None = None, fleet_tanks: int = FLEET_RSS_TANKS) -> dict:
    with tempfile.TemporaryDirectory(prefix="tank_live_bench_") as tmp:
        work = Path(tmp)
        section = {"latency": latency_with_and_without(work), "cpu_one_tank": cpu_one_tank(work),
                   "cpu_fleet": cpu_fleet(work, fleet_tanks)}
    if results is not None:
        results["live"] = section
    return section


def markdown_lines(live: dict) -> list[str]:
    lat = live["latency"]
    ms = lambda d: f"{d['median'] * 1e3:.2f} / {d['p99'] * 1e3:.2f} / {d['max'] * 1e3:.2f}"  # noqa: E731
    return ["## Live server", "",
            f"Real time, T_s = {lat['sample_time_s']} s, {WINDOW:g} s windows in the same run; the server and "
            f"{CLIENTS} clients (each subscribed to every channel) attached in the second:", "",
            "| window | samples | missed | latency median / p99 / max [ms] |", "|---|---|---|---|",
            *(f"| {k} the server | {lat[k]['samples']} | {lat[k]['missed']} | {ms(lat[k]['latency_s'])} |"
              for k in ("without", "with")), "",
            f"p99 with - without: {lat['extra_p99_s'] * 1e3:+.2f} ms (target <= {LATENCY_EXTRA_TARGET * 1e3:g} ms).", "",
            "| live process CPU, T_s = 2 s, 3 clients | % of one core |", "|---|---|",
            f"| 1 tank | {live['cpu_one_tank']['cpu_percent']:.1f} |",
            f"| {live['cpu_fleet']['tanks']} tanks (fleet) | {live['cpu_fleet']['cpu_percent']:.1f} |", ""]


if __name__ == "__main__":
    tanks = int(sys.argv[1]) if len(sys.argv) > 1 else FLEET_RSS_TANKS
    out = run(fleet_tanks=tanks)
    print(json.dumps(out, indent=2))
    print("\n".join(markdown_lines(out)))
