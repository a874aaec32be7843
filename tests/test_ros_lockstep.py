"""The run script in lockstep: it reproduces the offline closed loop, is repeatable, and
records a complete bag (rosbags-readable, MCAP, stamped by sample) that report.py turns
into the figure and the metrics table.

Each mode runs twice, each run in its own ROS domain (the session's ``lockstep_runs``,
conftest.py, shared with test_ros_bag_stamps); the first run of each mode also has an Echo
process subscribed to every topic of the stack."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from rclpy.expand_topic_name import expand_topic_name
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from support.bags import PER_SAMPLE
from support.limits import T_S
from support.runs import NS, TYPES
from tank_bringup_scripts.closed_loop import ClosedLoopResult
from tank_bringup_scripts.scenario import paper_scenario
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters
from support.limits import PAPER_MODES as MODES

pytestmark = pytest.mark.ros

DURATION = paper_scenario().duration  # [s]
SAMPLES = round(DURATION / T_S)
T_S_NS = round(T_S * 1e9)
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope="module")
def runs(lockstep_runs):
    return lockstep_runs


@pytest.fixture(scope="module")
def offline(offline_paper):
    return offline_paper


def bag_values(bag: Path, topic: str) -> list[tuple[int, object]]:
    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return [(stamp, TYPESTORE.deserialize_cdr(raw, c.msgtype)) for c, stamp, raw in reader.messages(connections)]


# -- 1. lockstep reproduces the offline loop -------------------------------------------------------

@pytest.mark.parametrize("mode", MODES)
def test_lockstep_csv_equals_offline(runs, offline, mode):
    ros = ClosedLoopResult.read_csv(runs[mode][0]["csv"], mode)
    ref = offline[mode]
    assert len(ros.t) == SAMPLES
    np.testing.assert_array_equal(ros.t, T_S * np.arange(SAMPLES))
    diff = np.abs(ros.inlet_flow - ref.inlet_flow)
    print(f"{mode}: largest |inlet flow ROS - offline| = {diff.max():.3e} m^3/s")
    assert diff.max() <= 1e-9, f"sample {int(diff.argmax())}: {ros.inlet_flow[diff.argmax()]} vs {ref.inlet_flow[diff.argmax()]}"
    np.testing.assert_allclose(ros.level, ref.level, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ros.level_estimate, ref.level_estimate, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ros.disturbance_estimate, ref.disturbance_estimate, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ros.reference, ref.reference)


@pytest.mark.parametrize("mode", MODES)
def test_lockstep_inlet_flow_topic_equals_offline(runs, offline, mode):
    """The commands on /tank/inlet_flow themselves, not only the controller's status."""
    flows = np.array([msg.data for _, msg in bag_values(runs[mode][0]["bag"], "/tank/inlet_flow")])
    assert len(flows) == SAMPLES
    diff = np.abs(flows - offline[mode].inlet_flow)
    assert diff.max() <= 1e-9, f"sample {int(diff.argmax())} differs by {diff.max()}"


@pytest.mark.parametrize("mode", MODES)
def test_lockstep_is_repeatable(runs, mode):
    first, second = (Path(r["csv"]).read_text().splitlines() for r in runs[mode])
    column = first[0].split(",").index("inlet_flow_m3s")
    flows = [[line.split(",")[column] for line in lines[1:]] for lines in (first, second)]
    assert len(flows[0]) == len(flows[1]) == SAMPLES
    assert flows[0] == flows[1]  # repr() of the floats: bitwise equal
    a, b = (ClosedLoopResult.read_csv(r["csv"]) for r in runs[mode])
    for name in ("t", "reference", "level", "level_estimate", "disturbance_estimate"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


# -- 4. the bag -------------------------------------------------------------------------------------

@pytest.mark.parametrize("mode", MODES)
def test_bag_metadata(runs, mode):
    bag = runs[mode][0]["bag"]
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == "mcap"
    assert all(p.endswith(".mcap") and (bag / p).is_file() for p in info["relative_file_paths"])
    types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in info["topics_with_message_count"]}
    assert types == TYPES
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]}
    assert info["message_count"] == sum(counts.values())
    # sim time: the bag spans the samples t_0 = 0 .. t_{SAMPLES-1}, not the wall epoch
    assert info["starting_time"]["nanoseconds_since_epoch"] == 0
    assert info["duration"]["nanoseconds"] == (SAMPLES - 1) * T_S_NS


@pytest.mark.parametrize("mode", MODES)
def test_bag_counts_types_and_stamps(runs, mode):
    bag = runs[mode][0]["bag"]
    with Reader(bag) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TYPES
        counts = {c.topic: c.msgcount for c in reader.connections}
        stamps = [stamp for _, stamp, _ in reader.messages()]
    for name in PER_SAMPLE:
        assert counts[expand_topic_name(name, "probe", NS)] == SAMPLES, name
    assert counts[expand_topic_name("reference_trajectory", "probe", NS)] == 1
    assert counts[expand_topic_name("controller_mode", "probe", NS)] == 1
    assert counts[expand_topic_name("setpoint", "probe", NS)] == 0  # the paper reference has 3 breakpoints: a trajectory
    assert min(stamps) >= 0
    assert max(stamps) <= round(DURATION * 1e9), f"stamp {max(stamps)} ns is not sim time"
    # /clock: once per sample (plus repeats while a command is awaited), every t_k once in order
    clock = [msg.clock.sec * 10**9 + msg.clock.nanosec for _, msg in bag_values(bag, "/clock")]
    assert sorted(set(clock)) == [k * T_S_NS for k in range(SAMPLES)]
    assert clock == sorted(clock)
    assert counts["/clock"] == len(clock) >= SAMPLES
    # stamped by sample, in both runs: the k-th message of every per-sample topic at t_k = k*T_s exactly
    for run in runs[mode]:
        with Reader(run["bag"]) as reader:
            times = {expand_topic_name(name, "probe", NS): [] for name in PER_SAMPLE}
            for connection, stamp, _ in reader.messages([c for c in reader.connections if c.topic in times]):
                times[connection.topic].append(stamp)
        for topic, stamps in times.items():
            assert stamps == [k * T_S_NS for k in range(SAMPLES)], (run["bag"], topic)


@pytest.mark.parametrize("mode", MODES)
def test_bag_counts_equal_what_an_echo_saw(runs, mode):
    """A separate subscriber (like ``ros2 topic echo``) counted what was published."""
    bag, echo = runs[mode][0]["bag"], runs[mode][0]["echo_counts"]
    with Reader(bag) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    for topic in [expand_topic_name(n, "probe", NS) for n in PER_SAMPLE] + ["/clock", "/tank/reference_trajectory", "/tank/controller_mode"]:
        assert counts[topic] == echo.get(topic, 0), f"{topic}: bag {counts[topic]}, echo {echo.get(topic, 0)}"


@pytest.mark.parametrize("mode", MODES)
def test_bag_diagnostics_one_status_per_sample(runs, mode):
    from tank_bringup_scripts.bag_io import statuses

    bag = runs[mode][0]["bag"]
    controller = [s for s in statuses(bag, "/tank/controller") if "t_s" in s]
    assert [float(s["t_s"]) for s in controller] == [T_S * k for k in range(SAMPLES)]
    assert {s["mode"] for s in controller} == {mode}
    assert all(s["status"] == "optimal" for s in controller), {s["status"] for s in controller}
    plant = statuses(bag, "/tank/plant")
    assert [float(s["sim_time_s"]) for s in plant] == [T_S * k for k in range(SAMPLES)]


def test_report_on_both_bags(runs, offline, tmp_path, capsys):
    from tank_bringup_scripts import report
    from tank_bringup_scripts.metrics import compute_metrics, metrics_table

    png = tmp_path / "figure.png"
    assert report.main([str(runs["nmpc"][0]["bag"]), str(runs["lmpc"][0]["bag"]), "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    header = next(line for line in out.splitlines() if line.startswith("| metric"))
    assert header.split("|")[2:4] == [" NMPC ", " LMPC "]
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:4]]
            for line in out.splitlines() if line.startswith("| ") and not line.startswith("| metric")}
    assert rows["constraint violations [samples]"] == ["0", "0"]
    iae = [float(v) for v in rows["IAE [m s]"]]
    assert all(0 < v < DURATION for v in iae)
    # the same figures of merit as the offline loop (all but the solve times)
    params, settings = load_tank_parameters(), load_mpc_settings()
    expected = metrics_table({m: compute_metrics(r.t, r.reference, r.level, r.inlet_flow, r.solve_time, params,
                                                 settings, r.initial_flow) for m, r in offline.items()})
    for line in expected.splitlines()[2:]:
        label = line.split("|")[1].strip()
        if "solve time" not in label:
            assert rows[label] == [c.strip() for c in line.split("|")[2:4]], label
    print(out)
