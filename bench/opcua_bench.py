"""The OPC UA loop of the benchmark: the PLC stand-in and the bridge on this machine, security on
(Basic256Sha256 SignAndEncrypt, certificates, user and password), with the estimator, the
controller and the reference publisher, on wall time at the tank's T_s.

Per sample: from the bridge's publication of the level (its DDS source timestamp, right after
it read the tag) to the PLC's receipt of the setpoint write that it brings about (the
stand-in's ``--write-log``, the same wall clock): every flow within T_s/2, latency p99 at most
:data:`OPCUA_P99_TARGET`. ``python -m bench.opcua_bench [SECONDS]`` runs it alone.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.ros_support import NODE_MODULES, Observer, distribution, outcome, ros_env, start_node, stop_nodes
from tank_bringup_scripts.latency import judge_latencies
from tank_plant.model import load_tank_parameters
from tank_plant.opcua_certs import BRIDGE_URI, STAND_IN_URI, make_certificate

OPCUA_DURATION = 600.0  # s of wall time, after the warm-up
OPCUA_P99_TARGET = 0.020  # s
WARM_UP = 10.0  # s
PORT = 48_411


def opcua_loop(domain: int, work: Path, duration: float = OPCUA_DURATION) -> dict:
    T_s = load_tank_parameters().T_s
    keys = work / "opcua"
    server, bridge = make_certificate(keys, "stand_in", STAND_IN_URI, server=True), make_certificate(keys, "bridge", BRIDGE_URI)
    password = keys / "password"
    password.write_text("bench password\n")
    endpoint, writes = f"opc.tcp://127.0.0.1:{PORT}/tank", work / "writes.txt"
    env = ros_env(domain)
    stand_in = subprocess.Popen(
        [sys.executable, "-m", "tank_plant.opcua_server", "--endpoint", endpoint, "--certificate", str(server.certificate),
         "--private-key", str(server.private_key), "--trust", str(bridge.certificate), "--password-file", str(password),
         "--write-log", str(writes)], env=env, stdout=subprocess.PIPE, stderr=open(work / "stand_in.log", "w"),
        text=True, start_new_session=True)
    processes = [stand_in]
    observer = Observer(domain, ["/tank"])
    try:
        if "stand-in ready" not in stand_in.stdout.readline():
            raise RuntimeError(f"the stand-in did not start: {(work / 'stand_in.log').read_text()[-2000:]}")
        for name in ("reference_publisher", "estimator", "controller"):
            processes.append(start_node(NODE_MODULES[name], [], env, work / f"{name}.log"))
        processes.append(start_node("tank_plant.opcua_bridge", [
            "-p", f"endpoint:={endpoint}", "-p", f"security.certificate:={bridge.certificate}",
            "-p", f"security.private_key:={bridge.private_key}", "-p", f"security.server_certificate:={server.certificate}",
            "-p", f"security.password_file:={password}"], env, work / "bridge.log"))
        observer.spin_for(WARM_UP)
        observer.clear()
        t_start = time.time()
        observer.spin_for(duration)
        window_end = time.time()
        observer.spin_for(T_s)
    finally:
        stop_nodes(processes)
        observer.close()
    levels = [t for t in observer.published["/tank"]["level"] if t <= window_end]
    written = [float(line.split()[0]) for line in writes.read_text().splitlines() if float(line.split()[0]) >= t_start]
    latencies, late = judge_latencies(levels, written, T_s / 2, T_s / 2)
    missed = len(late)
    expected = int((window_end - t_start) / T_s)
    return {"sample_time_s": T_s, "duration_s": window_end - t_start, "samples": len(levels),
            "samples_expected": expected, "missed_flows": missed, "latency_s": distribution(latencies),
            "security": "Basic256Sha256 SignAndEncrypt, user name and password"}


def target(opcua: dict) -> list[dict]:
    return [outcome("opcua_missed", f"OPC UA loop, {opcua['duration_s']:.0f} s: levels without a PLC write within "
                     "T_s/2", opcua["missed_flows"], "==", 0, "count", "opcua.missed_flows"),
            outcome("opcua_latency_p99", "OPC UA loop: level publication -> setpoint write at the PLC, p99",
                     opcua["latency_s"]["p99"], "<=", OPCUA_P99_TARGET, "s", "opcua.latency_s.p99")]


if __name__ == "__main__":
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else OPCUA_DURATION
    with tempfile.TemporaryDirectory(prefix="tank_opcua_bench_") as tmp:
        print(json.dumps(opcua_loop(70, Path(tmp), seconds), indent=2))
