"""Reading the stack's bags (rosbags, no rclpy): samples, message counts, recovery.

A lockstep or accelerated run publishes, per sample k: the plant's
``true_level`` (the k-th message is sample k) and the controller's status on
``/diagnostics`` (its values ``t_s``, ``reference_m``, ``level_estimate_m``,
``disturbance_estimate_m3s``, ``inlet_flow_m3s``, ``solve_time_s``, ``mode``,
``status``). :func:`read_closed_loop` turns them into the rows of the offline CSV.

:func:`recover` rebuilds a readable bag from the MCAP file of a recorder that was
killed before it could write the summary and ``metadata.yaml``: it reads the
file record by record, keeps every complete chunk, and writes its messages into
a new bag.
"""
from __future__ import annotations

import math
import struct
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from tank_bringup_scripts.closed_loop import ClosedLoopResult

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def statuses(bag: str | Path, node: str) -> list[dict[str, str]]:
    """The values of every /diagnostics status named ``node`` (e.g. /tank/controller), in order."""
    rows = []
    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic == "/diagnostics"]
        for connection, _, raw in reader.messages(connections=connections):
            msg = TYPESTORE.deserialize_cdr(raw, connection.msgtype)
            for status in msg.status:
                if status.name == node:
                    rows.append({kv.key: kv.value for kv in status.values} | {"message": status.message})
    return rows


def message_counts(bag: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (message type, count), from the bag's metadata."""
    with Reader(bag) as reader:
        return {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}


def read_closed_loop(bag: str | Path, namespace: str, sample_time: float) -> ClosedLoopResult:
    """The samples of a run in the columns of the offline closed loop: the controller's
    per-sample status joined with the plant's (true level) on the sample k = t/T_s (in
    lockstep the controller solves at t_k exactly; accelerated, up to a /clock step later)."""
    def sample(t: str) -> int:
        return int(math.floor(float(t) / sample_time + 1e-6))

    samples = [s for s in statuses(bag, f"{namespace}/controller") if "t_s" in s]
    true_level = {sample(s["sim_time_s"]): float(s["level_m"]) for s in statuses(bag, f"{namespace}/plant")}
    samples = [s for s in samples if sample(s["t_s"]) in true_level]
    if not samples:
        raise ValueError(f"{bag}: no samples of {namespace} (no controller and plant status at the same time)")

    def column(key: str) -> np.ndarray:
        return np.array([float(s[key]) for s in samples])

    return ClosedLoopResult(
        mode=samples[0]["mode"], t=np.array([sample(s["t_s"]) * sample_time for s in samples]),
        reference=column("reference_m"),
        level=np.array([true_level[sample(s["t_s"])] for s in samples]),
        level_estimate=column("level_estimate_m"), disturbance_estimate=column("disturbance_estimate_m3s"),
        inlet_flow=column("inlet_flow_m3s"), solve_time=column("solve_time_s"),
        success=np.array([s["status"] == "optimal" for s in samples]), status=[s["status"] for s in samples],
        initial_flow=float(samples[0]["previous_input_m3s"]),
    )


# -- recovery of a bag whose recorder was killed ----------------------------------------------

_MAGIC = b"\x89MCAP0\r\n"


@dataclass
class Recovery:
    bag: Path
    messages: int
    chunks: int
    per_topic: dict[str, int]


def _records(data: bytes, start: int):
    """(opcode, body) of each complete record from ``start``; stops at a truncated one."""
    pos = start
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        end = pos + 9 + length
        if end > len(data):
            return
        yield opcode, data[pos + 9:end]
        pos = end


def _string(body: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", body, pos)
    return body[pos + 4:pos + 4 + n].decode(), pos + 4 + n


def recover(mcap_file: str | Path, output: str | Path) -> Recovery:
    """Write the messages of every complete chunk of ``mcap_file`` to a new bag ``output``."""
    data = Path(mcap_file).read_bytes()
    if not data.startswith(_MAGIC):
        raise ValueError(f"{mcap_file}: not an MCAP file")
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    messages: list[tuple[int, int, bytes]] = []
    chunks = 0

    def handle(opcode: int, body: bytes) -> None:
        if opcode == 0x03:  # schema: id, name, encoding, data
            (sid,) = struct.unpack_from("<H", body, 0)
            name, _ = _string(body, 2)
            schemas[sid] = name
        elif opcode == 0x04:  # channel: id, schema id, topic, message encoding, metadata
            cid, sid = struct.unpack_from("<HH", body, 0)
            topic, _ = _string(body, 4)
            channels[cid] = (topic, schemas.get(sid, ""))
        elif opcode == 0x05:  # message: channel, sequence, log time, publish time, data
            cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", body, 0)
            messages.append((cid, log_time, body[22:]))

    for opcode, body in _records(data, len(_MAGIC)):
        if opcode == 0x06:  # chunk: start, end, uncompressed size, crc, compression, records
            compression, pos = _string(body, 28)
            (size,) = struct.unpack_from("<Q", body, pos)
            if compression:
                raise ValueError(f"{mcap_file}: compressed chunks ({compression}) are not supported by recovery")
            inner = body[pos + 8:pos + 8 + size]
            for inner_op, inner_body in _records(inner, 0):
                handle(inner_op, inner_body)
            chunks += 1
        else:
            handle(opcode, body)
    per_topic: dict[str, int] = defaultdict(int)
    output = Path(output)
    with Writer(output, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for cid, (topic, msgtype) in channels.items():
            connections[cid] = writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        for cid, log_time, raw in messages:
            if cid in connections:
                writer.write(connections[cid], log_time, raw)
                per_topic[channels[cid][0]] += 1
    return Recovery(output, sum(per_topic.values()), chunks, dict(per_topic))

