"""The stack's bags (rosbag2 version 9, MCAP storage; no rclpy): stamps, writing, reading, recovery.

**Stamps by sample** (:class:`SampleClock`). Every message carries its publisher's DDS
source timestamp s (wall clock at publish, ns). On sim time (lockstep, accelerated) the
plant publishes ``/clock`` = t_k before anything of sample k, and in lockstep it publishes
/clock = t_{k+1} only after the sample's last message that it waits for (the command).
A message is logged at

    log_time(s) = c_j  with  j = argmax { s_j : s_j <= s },

the value c_j [ns of sim time] of the latest /clock message whose source timestamp s_j is
not later than s (0 before the first /clock): in lockstep exactly t_k for every message
published between /clock = t_k and /clock = t_{k+1}, that is for every message of sample k
as long as each node publishes the message that the loop waits for (the estimator's
``state_estimate``, the controller's ``inlet_flow``) after its other messages of the sample;
accelerated, the sim time at publish to within one ``clock_step``. On wall time (realtime, no /clock) log_time = s: t_k plus the
loop's latency. The MCAP ``publish_time`` of every message is s.

**Writing** (:class:`BagWriter`) with the public API of Foxglove's ``mcap`` writer: profile
``ros2``, schemas ``ros2msg`` with the message definitions and RIHS01 type hashes that
rosbag2 writes (from the rosbags typestore), channels ``cdr`` with the metadata
``offered_qos_profiles`` and ``topic_type_hash``; :meth:`BagWriter.flush` closes the chunk in
progress and hands it to the OS, so a writer killed with SIGKILL leaves every chunk flushed
before; :meth:`BagWriter.close` writes the summary and rosbag2's ``metadata.yaml``.

**Reading**: a lockstep or accelerated run publishes, per sample k, the plant's
``true_level`` (the k-th message is sample k) and the controller's status on
``/diagnostics`` (its values ``t_s``, ``reference_m``, ``level_estimate_m``,
``disturbance_estimate_m3s``, ``inlet_flow_m3s``, ``solve_time_s``, ``mode``,
``status``). :func:`read_closed_loop` turns them into the rows of the offline CSV.

**Recovery** (:func:`recover`) of the MCAP file of a recorder that was killed before it
could write the summary and ``metadata.yaml``: ``mcap``'s stream reader reads it record by
record, each chunk checked against its CRC, up to the first incomplete record, and the
messages of every complete chunk are written into a new bag.
"""
from __future__ import annotations

import bisect
import math
import struct
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer as McapWriter
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore


if TYPE_CHECKING:  # the recorder needs none of the closed loop (solvers, integrator) at start-up
    from tank_bringup_scripts.closed_loop import ClosedLoopResult

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
#: The ROS distribution whose message definitions (TYPESTORE) the bags carry.
ROS_DISTRO = "jazzy"
BAG_VERSION = 9
#: How long [ns of source time] /clock values are kept for messages that arrive late.
CLOCK_HISTORY_NS = 10_000_000_000


# -- stamps by sample --------------------------------------------------------------------------

class SampleClock:
    """log_time(s) of a message published at DDS source timestamp s (see the module docstring).

    ``sim_time``: stamps from the /clock messages given to :meth:`add_clock`; else s itself.
    /clock messages come from one publisher over a reliable channel, so they arrive in the
    order of their source timestamps: once a /clock published after s has arrived,
    :meth:`resolved` (s) is true and log_time(s) is final."""

    def __init__(self, sim_time: bool) -> None:
        self.sim_time = sim_time
        self._sources: list[int] = []  # s_j [ns, wall], ascending
        self._values: list[int] = []  # c_j [ns, sim time]

    def add_clock(self, source_ns: int, value_ns: int) -> None:
        """A /clock message with the sim time ``value_ns``, published at ``source_ns``."""
        i = bisect.bisect_right(self._sources, source_ns)
        self._sources.insert(i, source_ns)
        self._values.insert(i, value_ns)
        old = bisect.bisect_left(self._sources, self._sources[-1] - CLOCK_HISTORY_NS)
        if old > 1:  # keep one /clock before the window for the messages of its sample
            del self._sources[:old - 1], self._values[:old - 1]

    def resolved(self, source_ns: int) -> bool:
        """Every /clock that can stamp a message published at ``source_ns`` has arrived."""
        return not self.sim_time or (bool(self._sources) and source_ns < self._sources[-1])

    def log_time(self, source_ns: int) -> int:
        if not self.sim_time:
            return source_ns
        j = bisect.bisect_right(self._sources, source_ns)
        return self._values[j - 1] if j else 0


# -- writing -----------------------------------------------------------------------------------

class _PlainDumper(getattr(yaml, "CSafeDumper", yaml.SafeDumper)):
    """YAML as rosbag2 writes it: block style, keys in order, no anchors for repeated values."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def _yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_PlainDumper, sort_keys=False, default_flow_style=False)


def message_definition(msgtype: str) -> tuple[str, str]:
    """(msgdef text, RIHS01 hash) of ``pkg/msg/Name``, as rosbag2 stores them."""
    return TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0], TYPESTORE.hash_rihs01(msgtype)


class BagWriter:
    """A new rosbag2 bag directory ``path`` (version 9, MCAP storage: ``<name>_0.mcap``).

    :meth:`add_topic` once per topic, :meth:`write` per message (log and publish time in ns,
    CDR data), :meth:`flush` to put every message so far on disk in complete chunks,
    :meth:`close` for the summary and ``metadata.yaml``. The file is rosbags- and
    ``ros2 bag``-readable; the metadata has what rosbags' own Writer writes (per-topic counts,
    offered QoS profiles, type hashes, starting time and duration of the log times)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.path.mkdir(parents=True)
        except FileExistsError:
            raise FileExistsError(f"bag directory {self.path} exists already; not overwriting") from None
        self.file_name = f"{self.path.name}_0.mcap"
        self._file = (self.path / self.file_name).open("xb")
        self._mcap = McapWriter(self._file, compression=CompressionType.ZSTD)
        self._mcap.start(profile="ros2")
        self._schemas: dict[str, int] = {}
        self.topics: list[dict[str, Any]] = []  # rosbag2 topic_metadata, in channel id order
        self.counts: list[int] = []
        self.start_ns: int | None = None
        self.end_ns: int | None = None

    def add_topic(self, name: str, msgtype: str, offered_qos_profiles: list[dict[str, Any]],
                  msgdef: str | None = None, type_hash: str | None = None) -> int:
        """Register a topic (msgdef and hash default to the typestore's); returns its channel id."""
        if any(t["name"] == name for t in self.topics):
            raise ValueError(f"topic {name} added twice")
        if msgdef is None or type_hash is None:
            msgdef, type_hash = message_definition(msgtype)
        if msgtype not in self._schemas:
            self._schemas[msgtype] = self._mcap.register_schema(msgtype, "ros2msg", msgdef.encode())
        qos_text = _yaml(offered_qos_profiles).strip()
        channel = self._mcap.register_channel(name, "cdr", self._schemas[msgtype],
                                              {"offered_qos_profiles": qos_text, "topic_type_hash": type_hash})
        self.topics.append({"name": name, "type": msgtype, "serialization_format": "cdr",
                            "offered_qos_profiles": offered_qos_profiles, "type_description_hash": type_hash})
        self.counts.append(0)
        return channel

    def write(self, channel: int, log_time: int, publish_time: int, data: bytes) -> None:
        self._mcap.add_message(channel, log_time=log_time, data=data, publish_time=publish_time)
        self.counts[channel - 1] += 1
        self.start_ns = log_time if self.start_ns is None else min(self.start_ns, log_time)
        self.end_ns = log_time if self.end_ns is None else max(self.end_ns, log_time)

    def flush(self) -> None:
        """Close the chunk in progress (if it has messages) and hand the file to the OS."""
        self._mcap.flush()

    def metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` of ``metadata.yaml``."""
        start = self.start_ns or 0
        duration = (self.end_ns - start) if self.end_ns is not None else 0
        count = sum(self.counts)
        return {
            "version": BAG_VERSION, "storage_identifier": "mcap", "relative_file_paths": [self.file_name],
            "duration": {"nanoseconds": duration}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [{"topic_metadata": topic, "message_count": n}
                                          for topic, n in zip(self.topics, self.counts)],
            "compression_format": "", "compression_mode": "",
            "files": [{"path": self.file_name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": count}],
            "custom_data": None, "ros_distro": ROS_DISTRO,
        }

    def close(self) -> None:
        info = self.metadata()
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": _yaml(info).strip(),
                                            "ROS_DISTRO": ROS_DISTRO})
        self._mcap.finish()
        self._file.close()
        text = _yaml({"rosbag2_bagfile_information": info})
        tmp = self.path / "metadata.yaml.tmp"
        tmp.write_text(text)
        tmp.replace(self.path / "metadata.yaml")


# -- reading -----------------------------------------------------------------------------------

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


def read_closed_loop(bag: str | Path, namespace: str, sample_time: float) -> "ClosedLoopResult":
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

    from tank_bringup_scripts.closed_loop import ClosedLoopResult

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

@dataclass
class Recovery:
    bag: Path
    messages: int
    chunks: int
    per_topic: dict[str, int]


#: What reading the first incomplete record of a truncated file raises: the end of the file in
#: a record's body (mcap's EndOfFile) or in one of its fixed-size fields (struct.error).
_TRUNCATED = (EndOfFile, struct.error)


def recover(mcap_file: str | Path, output: str | Path) -> Recovery:
    """Write the messages of every complete chunk of ``mcap_file`` to a new bag ``output``
    (same topics, schemas, QoS, log and publish times)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    chunks = 0
    with open(mcap_file, "rb") as stream:
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)
        try:
            for record in reader.records:
                if not isinstance(record, Chunk):
                    continue
                content = breakup_chunk(record, validate_crc=True)
                chunks += 1
                for inner in content:
                    if isinstance(inner, Schema):
                        schemas[inner.id] = inner
                    elif isinstance(inner, Channel):
                        channels[inner.id] = inner
                    elif isinstance(inner, Message):
                        messages.append(inner)
        except InvalidMagic:
            if chunks == 0:
                raise ValueError(f"{mcap_file}: not an MCAP file") from None
        except _TRUNCATED:
            pass  # the end of what the killed writer had flushed
    writer = BagWriter(output)
    ids = {}
    for cid, channel in channels.items():
        schema = schemas[channel.schema_id]
        ids[cid] = writer.add_topic(channel.topic, schema.name,
                                    yaml.safe_load(channel.metadata.get("offered_qos_profiles", "")) or [],
                                    msgdef=schema.data.decode(), type_hash=channel.metadata.get("topic_type_hash"))
    per_topic: dict[str, int] = defaultdict(int)
    for message in messages:
        writer.write(ids[message.channel_id], message.log_time, message.publish_time, message.data)
        per_topic[channels[message.channel_id].topic] += 1
    writer.close()
    return Recovery(Path(output), len(messages), chunks, dict(per_topic))
