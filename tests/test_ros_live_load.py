"""Load on the live server in real time (T_s = 2 s): a client that connects, subscribes to every
channel and never reads (a raw socket: nothing drains its TCP buffer), and 20 clients connecting,
subscribing and disconnecting for 60 s, delay no flow (each level's flow within T_s/2 of it), and
the live process's memory stays bounded."""
from __future__ import annotations

import base64
import json
import os
import socket
import sys
import threading
import time

import psutil
import pytest
from std_msgs.msg import Float64

from support.foxglove_client import SUBPROTOCOL, FoxgloveClient, free_port
from support.probe import Probe
from support.processes import NodeProcess, wait_for
from tank_plant.ros.delivery import WithMessageInfo

pytestmark = [pytest.mark.ros, pytest.mark.realtime, pytest.mark.window]

T_S = 2.0
LOAD_SECONDS = 60.0
CHURNING = 20
#: RSS the live process may grow by over the load [MB].
RSS_GROWTH_MB = 40.0


def never_reading_client(port: int) -> socket.socket:
    """A WebSocket client that upgrades, subscribes to channels 1..64 and then never reads."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
                  ).encode())
    subscribe = json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": i} for i in range(1, 65)]})
    payload = subscribe.encode()
    mask = os.urandom(4)
    header = bytes([0x81, 0x80 | 126]) + len(payload).to_bytes(2, "big") + mask
    sock.sendall(header + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    return sock


def test_a_stuck_client_and_20_churning_clients_delay_no_flow(ros_env, tmp_path):
    port = free_port()
    run = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--quiet", "--clock", "realtime", "--duration",
                       str(LOAD_SECONDS + 40), "--live", str(port), "--domain-id", ros_env["ROS_DOMAIN_ID"]],
                      ros_env, tmp_path / "run.log")
    probe = Probe(ros_env)
    published = {"level": [], "inlet_flow": []}

    def record(topic):
        return WithMessageInfo(lambda _m, info: published[topic].append(info["source_timestamp"] / 1e9))

    for topic in published:
        probe.node.create_subscription(Float64, f"/tank/{topic}", record(topic), 100)
    stuck, stop = None, threading.Event()
    sessions = [0]

    def churn():
        while not stop.is_set():
            client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=10)
            client.wait_channels(["/tank/level"])
            client.subscribe(["/tank/level", "/tank/inlet_flow", "/diagnostics", "/tank/state_estimate"])
            time.sleep(0.5)
            client.close()
            sessions[0] += 1

    threads = [threading.Thread(target=churn, daemon=True) for _ in range(CHURNING)]
    try:
        first = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=90)
        first.wait_channels(["/tank/level"])
        first.close()
        live = next(p for p in psutil.Process(run.pid).children(recursive=True)
                    if "tank_bringup_scripts.live" in " ".join(p.cmdline()))
        wait_for(lambda: len(published["inlet_flow"]) >= 3, 60, "the loop running")
        stuck = never_reading_client(port)
        for t in threads:
            t.start()
        rss_start = live.memory_info().rss / 2**20
        rss = []
        start, window_start = time.monotonic(), time.time()
        while time.monotonic() - start < LOAD_SECONDS:
            time.sleep(5.0)
            rss.append(live.memory_info().rss / 2**20)
            assert run.alive(), run.output()[-3000:]
        window_end = time.time()
        stop.set()
        for t in threads:
            t.join(15)
        wait_for(lambda: any(t > window_end for t in published["inlet_flow"]), 2 * T_S, "the window's last flow")
    finally:
        stop.set()
        if stuck is not None:
            stuck.close()
        probe.close()
        run.stop()
    levels = [t for t in published["level"] if window_start <= t <= window_end]
    flows = published["inlet_flow"]
    late = [t for t in levels if not any(t < f <= t + T_S / 2 for f in flows)]
    latencies = [min(f - t for f in flows if f > t) for t in levels if any(f > t for f in flows)]
    print(f"{len(levels)} samples under load, {sessions[0]} client sessions, {len(late)} flows later than T_s/2; "
          f"latency max {max(latencies) * 1e3:.1f} ms; live RSS {rss_start:.0f} -> {max(rss):.0f} MB")
    assert len(levels) >= LOAD_SECONDS / T_S - 2
    assert sessions[0] >= CHURNING * 10
    assert not late, late
    assert max(rss) - rss_start <= RSS_GROWTH_MB, rss
