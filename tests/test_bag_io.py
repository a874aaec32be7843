"""The bag layer without ROS processes (milliseconds each): stamps by sample, the MCAP writer
against rosbags' own Writer, and recovery of a truncated file with mcap's stream reader."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from tank_bringup_scripts.bag_io import TYPESTORE, BagWriter, SampleClock, recover

S = 1_000_000_000
T_S = 2 * S
INFINITE = {"sec": 9223372036, "nsec": 854775807}
QOS = {"history": "keep_last", "depth": 100, "reliability": "reliable", "durability": "volatile",
       "deadline": INFINITE, "lifespan": INFINITE, "liveliness": "automatic", "liveliness_lease_duration": INFINITE,
       "avoid_ros_namespace_conventions": False}
LATCHED = QOS | {"depth": 1, "durability": "transient_local"}
TOPICS = [("/tank/level", "std_msgs/msg/Float64", QOS), ("/tank/setpoint", "std_msgs/msg/Float64", LATCHED),
          ("/tank/state_estimate", "sensor_msgs/msg/JointState", QOS),
          ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", QOS), ("/clock", "rosgraph_msgs/msg/Clock", QOS)]


def rosbags_qos(d: dict) -> Qos:
    def time(t: dict) -> QosTime:
        return QosTime(sec=t["sec"], nsec=t["nsec"])
    return Qos(history=QosHistory[d["history"].upper()], depth=d["depth"],
               reliability=QosReliability[d["reliability"].upper()], durability=QosDurability[d["durability"].upper()],
               deadline=time(d["deadline"]), lifespan=time(d["lifespan"]),
               liveliness=QosLiveliness[d["liveliness"].upper()],
               liveliness_lease_duration=time(d["liveliness_lease_duration"]),
               avoid_ros_namespace_conventions=d["avoid_ros_namespace_conventions"])


def float64(value: float) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types["std_msgs/msg/Float64"](data=value), "std_msgs/msg/Float64"))


def messages() -> list[tuple[int, int, int, bytes]]:
    """(topic index, log time, publish time, CDR) of a small run: 5 samples, a setpoint never."""
    Clock, Time = TYPESTORE.types["rosgraph_msgs/msg/Clock"], TYPESTORE.types["builtin_interfaces/msg/Time"]
    JointState, Header = TYPESTORE.types["sensor_msgs/msg/JointState"], TYPESTORE.types["std_msgs/msg/Header"]
    Array = TYPESTORE.types["diagnostic_msgs/msg/DiagnosticArray"]
    out = []
    for k in range(5):
        stamp = Time(sec=2 * k, nanosec=0)
        wall = 1_700_000_000 * S + k * 50_000_000
        clock = TYPESTORE.serialize_cdr(Clock(clock=stamp), "rosgraph_msgs/msg/Clock")
        estimate = TYPESTORE.serialize_cdr(JointState(header=Header(stamp=stamp, frame_id=""), name=["h"],
                                                      position=np.array([0.4 + k]), velocity=np.array([]),
                                                      effort=np.array([])),
                                           "sensor_msgs/msg/JointState")
        diagnostics = TYPESTORE.serialize_cdr(Array(header=Header(stamp=stamp, frame_id=""), status=[]),
                                              "diagnostic_msgs/msg/DiagnosticArray")
        out += [(4, k * T_S, wall, bytes(clock)), (0, k * T_S, wall + 1000, float64(0.4 + k)),
                (2, k * T_S, wall + 2000, bytes(estimate)), (3, k * T_S, wall + 3000, bytes(diagnostics))]
    return out


# -- stamps by sample ---------------------------------------------------------------------------

def test_sample_clock_stamps_each_message_with_the_latest_clock_published_before_it():
    stamps = SampleClock(sim_time=True)
    assert stamps.log_time(50) == 0 and not stamps.resolved(50)  # before any /clock: sim time 0, not final yet
    stamps.add_clock(100, 0)
    stamps.add_clock(200, T_S)
    stamps.add_clock(250, T_S)  # repeated while the plant waits for the command
    assert [stamps.log_time(s) for s in (50, 100, 150, 199, 200, 249, 250, 10**6)] == [0, 0, 0, 0, T_S, T_S, T_S, T_S]
    assert stamps.resolved(249) and not stamps.resolved(250) and not stamps.resolved(300)
    stamps.add_clock(300, 2 * T_S)
    assert stamps.resolved(250) and stamps.log_time(300) == 2 * T_S and stamps.log_time(299) == T_S


def test_sample_clock_takes_a_clock_that_arrives_out_of_order():
    stamps = SampleClock(sim_time=True)
    stamps.add_clock(300, 2 * T_S)
    stamps.add_clock(100, 0)
    stamps.add_clock(200, T_S)
    assert [stamps.log_time(s) for s in (100, 220, 320)] == [0, T_S, 2 * T_S]


def test_sample_clock_forgets_old_clocks_but_the_one_before_the_window():
    stamps = SampleClock(sim_time=True)
    for k in range(100):
        stamps.add_clock(k * S, k * T_S)  # one /clock a wall second
    assert stamps.log_time(99 * S + 5) == 99 * T_S
    assert stamps.log_time(89 * S + 5) == 89 * T_S  # inside the 10 s window
    assert stamps.log_time(88 * S + 5) == 88 * T_S  # the last one before it stays
    assert len(stamps._sources) <= 12


def test_sample_clock_on_wall_time_is_the_publish_time():
    stamps = SampleClock(sim_time=False)
    assert stamps.resolved(123) and stamps.log_time(1_700_000_000 * S + 7) == 1_700_000_000 * S + 7


# -- writing: what rosbags' Writer writes --------------------------------------------------------

def write_both(tmp_path: Path) -> tuple[Path, Path]:
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    writer = BagWriter(ours)
    channels = [writer.add_topic(name, msgtype, [qos]) for name, msgtype, qos in TOPICS]
    with Writer(theirs, version=9, storage_plugin=StoragePlugin.MCAP) as reference:
        connections = [reference.add_connection(name, msgtype, typestore=TYPESTORE,
                                                offered_qos_profiles=[rosbags_qos(qos)])
                       for name, msgtype, qos in TOPICS]
        for i, log_time, publish_time, data in messages():
            writer.write(channels[i], log_time, publish_time, data)
            reference.write(connections[i], log_time, data)
    writer.close()
    return ours, theirs


def test_bag_writer_metadata_is_what_rosbags_writes(tmp_path):
    ours, theirs = write_both(tmp_path)
    a = yaml.safe_load((ours / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    b = yaml.safe_load((theirs / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert set(a) == set(b)
    assert a["relative_file_paths"] == ["ours_0.mcap"] and (ours / "ours_0.mcap").is_file()
    assert (a["ros_distro"], b["ros_distro"]) == ("jazzy", "rosbags")
    for key in ("version", "storage_identifier", "duration", "starting_time", "message_count",
                "topics_with_message_count", "compression_format", "compression_mode", "custom_data"):
        assert a[key] == b[key], key
    assert [{k: v for k, v in f.items() if k != "path"} for f in a["files"]] == \
           [{k: v for k, v in f.items() if k != "path"} for f in b["files"]]
    assert a["version"] == 9 and a["message_count"] == 20 and a["duration"]["nanoseconds"] == 4 * T_S
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in a["topics_with_message_count"]}
    assert counts == {"/tank/level": 5, "/tank/setpoint": 0, "/tank/state_estimate": 5, "/diagnostics": 5, "/clock": 5}
    assert "&id" not in (ours / "metadata.yaml").read_text()  # no YAML anchors: plain rosbag2 metadata


def test_bag_writer_reads_back_with_rosbags_as_rosbags_own_bag(tmp_path):
    ours, theirs = write_both(tmp_path)
    with Reader(ours) as a, Reader(theirs) as b:
        assert [(c.topic, c.msgtype, c.msgdef, c.digest, c.msgcount, c.ext) for c in a.connections] == \
               [(c.topic, c.msgtype, c.msgdef, c.digest, c.msgcount, c.ext) for c in b.connections]
        assert (a.duration, a.start_time, a.end_time, a.message_count) == \
               (b.duration, b.start_time, b.end_time, b.message_count)
        assert [(c.topic, t, d) for c, t, d in a.messages()] == [(c.topic, t, d) for c, t, d in b.messages()]


def test_bag_writer_mcap_has_the_ros2_profile_and_publish_times(tmp_path):
    ours, theirs = write_both(tmp_path)
    with (ours / "ours_0.mcap").open("rb") as f, (theirs / "theirs.mcap").open("rb") as g:
        a, b = make_reader(f, decoder_factories=[DecoderFactory()]), make_reader(g)
        assert a.get_header().profile == "ros2"
        summary, reference = a.get_summary(), b.get_summary()
        assert sorted((s.name, s.encoding, s.data) for s in summary.schemas.values()) == \
               sorted((s.name, s.encoding, s.data) for s in reference.schemas.values())
        for channel in summary.channels.values():
            assert channel.message_encoding == "cdr"
            qos = next(q for name, _, q in TOPICS if name == channel.topic)
            assert yaml.safe_load(channel.metadata["offered_qos_profiles"]) == [qos]
            assert channel.metadata["topic_type_hash"] == TYPESTORE.hash_rihs01(summary.schemas[channel.schema_id].name)
        decoded = [(c.topic, m.log_time, m.publish_time, ros) for _, c, m, ros in a.iter_decoded_messages()]
    expected = messages()
    assert [(TOPICS[i][0], log, pub) for i, log, pub, _ in expected] == [d[:3] for d in decoded]
    assert [ros.data for topic, _, _, ros in decoded if topic == "/tank/level"] == [0.4 + k for k in range(5)]


def test_bag_writer_refuses_an_existing_bag(tmp_path):
    (tmp_path / "bag").mkdir()
    with pytest.raises(FileExistsError, match="exists already"):
        BagWriter(tmp_path / "bag")


# -- recovery of a truncated file ---------------------------------------------------------------

def mcap_chunk_ends(data: bytes) -> list[int]:
    """The byte offsets where the chunk records of an MCAP file end, read by the format's
    framing (magic, then records of opcode u8, length u64 little-endian, body), not by the
    recovery: an independent count of what a truncation leaves."""
    ends, at = [], 8
    while at + 9 <= len(data):
        opcode, length = data[at], int.from_bytes(data[at + 1:at + 9], "little")
        at += 9 + length
        if opcode == 0x06 and at <= len(data):  # Chunk
            ends.append(at)
    return ends


def test_recover_keeps_every_chunk_flushed_before_any_truncation(tmp_path):
    """A writer killed at any byte: every message flushed before that byte is recovered, with its
    topic, log and publish time and data, and nothing else."""
    writer = BagWriter(tmp_path / "bag")
    channels = [writer.add_topic(name, msgtype, [qos]) for name, msgtype, qos in TOPICS]
    mcap_file = tmp_path / "bag" / "bag_0.mcap"
    flushed = []  # (file size after the flush, messages written so far)
    written = messages()
    for n, (i, log_time, publish_time, data) in enumerate(written, start=1):
        writer.write(channels[i], log_time, publish_time, data)
        if n % 2 == 0:
            writer.flush()
            flushed.append((mcap_file.stat().st_size, n))
    snapshot = mcap_file.read_bytes()  # as a SIGKILL leaves it: no summary, no metadata.yaml
    writer.close()
    sizes = {size for size, _ in flushed}
    chunk_ends = mcap_chunk_ends(snapshot)
    assert len(chunk_ends) == len(flushed) and [n for _, n in flushed] == list(range(2, len(written) + 1, 2))
    cuts = sorted(sizes | {s - 1 for s in sizes} | set(range(0, len(snapshot), len(snapshot) // 15))
                  | {end + d for end in chunk_ends for d in (-1, 0, 1)})  # a chunk record just (in)complete
    for cut in cuts:
        truncated = tmp_path / f"cut_{cut}.mcap"
        truncated.write_bytes(snapshot[:cut])
        if cut < 8:
            continue  # not even the magic: nothing to recover from
        result = recover(truncated, tmp_path / f"recovered_{cut}")
        # every chunk whose chunk record is complete before the cut (its message index, written
        # after it, need not be): 2 messages each
        complete = sum(1 for end in chunk_ends if end <= cut)
        assert (result.messages, result.chunks) == (2 * complete, complete), (cut, chunk_ends, result)
        expected = result.messages
        if cut in sizes:
            with Reader(result.bag) as reader:
                got = [(c.topic, t, d) for c, t, d in reader.messages()]
            assert sorted(got, key=lambda m: m[1]) == got
            assert sorted(got) == sorted((TOPICS[i][0], log, data) for i, log, _, data in written[:expected])
        shutil.rmtree(result.bag)
    full = recover(mcap_file, tmp_path / "recovered_full")  # a complete file: all of it
    assert full.messages == len(written) and full.per_topic["/tank/level"] == 5
    with (tmp_path / "recovered_full" / "recovered_full_0.mcap").open("rb") as f:
        times = [(c.topic, m.log_time, m.publish_time) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    assert times == [(TOPICS[i][0], log, pub) for i, log, pub, _ in written]


def test_recover_refuses_a_file_that_is_not_mcap(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP file"):
        recover(path, tmp_path / "out")
    assert not (tmp_path / "out").exists()
