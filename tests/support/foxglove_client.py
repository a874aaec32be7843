"""A Foxglove WebSocket client for the tests, on ``websockets`` (no Foxglove code): it speaks
the protocol itself (subprotocol ``foxglove.sdk.v1``), keeps everything the server sends, and
decodes message data with ``mcap-ros2-support`` from the ``ros2msg`` schema the server
advertised, so a wrong schema text fails to decode."""
from __future__ import annotations

import json
import socket
import struct
import threading
import time
from typing import Any

from mcap_ros2._dynamic import generate_dynamic
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from support.processes import wait_for

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA, TIME = 1, 2  # server binary opcodes
CLIENT_MESSAGE_DATA = 1


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now (and, as far as the OS can tell, for the next moment)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FoxgloveClient:
    def __init__(self, url: str, timeout: float = 60.0, read: bool = True) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=5)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.lock = threading.Lock()
        self.json: list[dict[str, Any]] = []
        self.data: list[tuple[int, int, bytes]] = []  # (subscription id, log time ns, payload)
        self.arrived: list[float] = []  # when each of self.data came [s, system clock]
        self.times: list[int] = []
        self.channels: dict[int, dict[str, Any]] = {}
        self.closed = False
        self._decoders: dict[str, Any] = {}
        self._next_id = 1
        if read:
            self.thread = threading.Thread(target=self._read, daemon=True)
            self.thread.start()

    def _read(self) -> None:
        try:
            for frame in self.ws:
                with self.lock:
                    if isinstance(frame, str):
                        message = json.loads(frame)
                        self.json.append(message)
                        if message["op"] == "advertise":
                            self.channels.update({c["id"]: c for c in message["channels"]})
                    elif frame[0] == MESSAGE_DATA:
                        sub, log_time = struct.unpack_from("<IQ", frame, 1)
                        self.data.append((sub, log_time, bytes(frame[13:])))
                        self.arrived.append(time.time())
                    elif frame[0] == TIME:
                        self.times.append(struct.unpack_from("<Q", frame, 1)[0])
        except ConnectionClosed:
            pass
        finally:
            self.closed = True

    # -- what came ------------------------------------------------------------------------------
    def ops(self, op: str) -> list[dict[str, Any]]:
        with self.lock:
            return [m for m in self.json if m["op"] == op]

    def statuses(self) -> list[str]:
        return [m["message"] for m in self.ops("status")]

    def channel(self, topic: str) -> dict[str, Any]:
        with self.lock:
            return next(c for c in self.channels.values() if c["topic"] == topic)

    def wait_channels(self, topics: list[str], timeout: float = 30.0) -> None:
        def advertised():
            with self.lock:
                return set(topics) <= {c["topic"] for c in self.channels.values()}
        wait_for(advertised, timeout, f"the server to advertise {topics}")

    def decoded(self, topic: str) -> list[tuple[int, Any]]:
        """(log time, message) of every message received on ``topic``, decoded from its advertised schema."""
        channel = self.channel(topic)
        name = channel["schemaName"]
        if name not in self._decoders:
            self._decoders[name] = generate_dynamic(name, channel["schema"])[name]
        with self.lock:
            data = [(t, payload) for sub, t, payload in self.data if sub == channel["id"]]
        return [(t, self._decoders[name](payload)) for t, payload in data]

    def arrivals(self, topic: str) -> list[float]:
        """When each message of ``topic`` came to this client [s, system clock], in order."""
        channel_id = self.channel(topic)["id"]
        with self.lock:
            return [t for (sub, _, _), t in zip(self.data, self.arrived) if sub == channel_id]

    # -- what goes ------------------------------------------------------------------------------
    def send(self, message: dict[str, Any] | str | bytes) -> None:
        self.ws.send(json.dumps(message) if isinstance(message, dict) else message)

    def subscribe(self, topics: list[str]) -> None:
        """Subscribe to ``topics`` (each with its channel id as the subscription id)."""
        self.send({"op": "subscribe", "subscriptions": [{"id": self.channel(t)["id"], "channelId": self.channel(t)["id"]}
                                                        for t in topics]})

    def advertise(self, topic: str, schema_name: str, encoding: str = "cdr") -> int:
        channel_id, self._next_id = self._next_id, self._next_id + 1
        self.send({"op": "advertise", "channels": [{"id": channel_id, "topic": topic, "encoding": encoding,
                                                    "schemaName": schema_name}]})
        return channel_id

    def publish(self, channel_id: int, payload: bytes) -> None:
        self.ws.send(struct.pack("<BI", CLIENT_MESSAGE_DATA, channel_id) + payload)

    def get_parameters(self, names: list[str], timeout: float = 15.0) -> dict[str, Any]:
        return self._parameters({"op": "getParameters", "parameterNames": names}, timeout)

    def set_parameters(self, values: dict[str, Any], timeout: float = 15.0) -> dict[str, Any]:
        return self._parameters({"op": "setParameters", "parameters": [{"name": k, "value": v} for k, v in values.items()]},
                                timeout)

    def _parameters(self, request: dict[str, Any], timeout: float) -> dict[str, Any]:
        request_id = f"r{self._next_id}"
        self._next_id += 1
        self.send({**request, "id": request_id})
        wait_for(lambda: any(m.get("id") == request_id for m in self.ops("parameterValues")), timeout,
                 f"the answer to {request['op']}")
        (answer,) = [m for m in self.ops("parameterValues") if m.get("id") == request_id]
        return {p["name"]: p.get("value") for p in answer["parameters"]}

    def close(self) -> None:
        self.ws.close()
