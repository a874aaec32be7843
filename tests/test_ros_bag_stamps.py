"""Bags stamped by sample, read as Foxglove reads them (``mcap`` + ``mcap-ros2-support``, not
rosbags): in lockstep the k-th message of every per-sample topic is logged at t_k = k*T_s
exactly; on wall time each message is logged at its publish time (its DDS source timestamp,
as an independent subscriber sees it), t_k plus the loop's latency."""
from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest
import yaml

from support.bags import PER_SAMPLE, read_mcap
from support.limits import CONTROLLER_DEFAULTS, T_S
from support.probe import Probe
from support.processes import NodeProcess, wait_for
from tank_bringup_scripts.scenario import paper_scenario
from support.limits import PAPER_MODES as MODES

pytestmark = pytest.mark.ros

NS = "/tank"


@pytest.mark.parametrize("mode", MODES)
def test_lockstep_bag_logs_every_sample_at_t_k(lockstep_runs, mode):
    """The first lockstep run of the paper's scenario of each mode (the session's ``lockstep_runs``)."""
    run = lockstep_runs[mode][0]
    T_ns = round(T_S * 1e9)
    samples = round(paper_scenario().duration / T_S)
    wall_start, wall_end = run["wall_start"], run["wall_end"]
    topics = read_mcap(run["bag"])
    grid = [k * T_ns for k in range(samples)]
    per_sample = {name: topics[f"{NS}/{name}"] for name in PER_SAMPLE}
    per_sample["/diagnostics (plant)"] = topics[f"diagnostics:{NS}/plant"]
    per_sample["/diagnostics (controller)"] = [s for s in topics[f"diagnostics:{NS}/controller"] if "t_s" in s[2]]
    wrong = {name: [k for k, (log, _, _) in enumerate(messages) if k >= samples or log != grid[k]]
             for name, messages in per_sample.items()}
    assert {name: len(messages) for name, messages in per_sample.items()} == dict.fromkeys(per_sample, samples)
    assert not any(wrong.values()), f"samples whose k-th log time != k*T_s: {wrong}"
    # the statuses say which sample they are: the same t_k
    for name, key in (("/diagnostics (plant)", "sim_time_s"), ("/diagnostics (controller)", "t_s")):
        assert [round(float(values[key]) * 1e9) for _, _, values in per_sample[name]] == grid, name
    checked = sum(len(messages) for messages in per_sample.values())
    clock = topics["/clock"]
    assert all(log == msg.clock.sec * 10**9 + msg.clock.nanosec for log, _, msg in clock)
    # publish_time: the publisher's wall clock (DDS source timestamp), inside the run
    everything = [m for messages in topics.values() for m in messages]
    assert all(wall_start <= publish <= wall_end for _, publish, _ in everything)
    print(f"lockstep: {checked} per-sample messages and statuses at t_k exactly ({samples} samples)")


@pytest.mark.realtime
def test_realtime_bag_logs_each_message_at_its_publish_time(ros_env, tmp_path):
    """Wall time: log time = publish time = the DDS source timestamp that a subscriber of our own
    sees; each sample's inlet_flow is logged after the plant's sample t_k (the publish time of its
    applied_inlet_flow), within the loop's latency (at most estimate_wait + a solve)."""
    from std_msgs.msg import Float64

    from tank_plant.ros.names import DATA_QOS

    T_s = 0.5  # this run's sample time [s], shorter than tank.yaml's
    params = tmp_path / "fast.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"sample_time": T_s}}}))
    probe = Probe(ros_env, name="stamp_probe")
    seen: dict[int, float] = {}  # source timestamp -> value of each inlet_flow the probe received
    probe.node.create_subscription(Float64, f"{NS}/inlet_flow",
                                   lambda msg, info: seen.__setitem__(info["source_timestamp"], msg.data), DATA_QOS)
    bag = tmp_path / "bag"
    process = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--mode", "nmpc", "--clock", "realtime",
                           "--duration", "600", "--params-file", str(params), "--bag", str(bag),
                           "--domain-id", ros_env["ROS_DOMAIN_ID"]], ros_env, tmp_path / "run.log", capture=True)
    try:  # progress lines once the recorder is ready; 6 commands later Ctrl-C: the recorder finalizes the bag
        wait_for(lambda: any(line.startswith("  t = ") for line in process.lines) or not process.alive(), 90,
                 "the run script's first progress line")
        first = len(seen)
        wait_for(lambda: len(seen) >= first + 6 or not process.alive(), 30, "6 inlet_flow commands")
        process.signal(signal.SIGINT)
        code = process.wait(20)
    finally:
        process.stop()
        probe.close()
    assert code == 130 and (bag / "metadata.yaml").is_file(), process.output()[-3000:]
    topics = read_mcap(bag)
    for messages in topics.values():
        assert all(log == publish for log, publish, _ in messages)
    flows = topics[f"{NS}/inlet_flow"]
    heard = [(log, msg.data) for log, _, msg in flows if log >= min(seen)]
    assert len(heard) >= 4 and all(seen.get(log) == data for log, data in heard), (heard, sorted(seen.items()))
    t_k = [log for log, _, _ in topics[f"{NS}/applied_inlet_flow"]]
    latency_bound = CONTROLLER_DEFAULTS["estimate_wait"] + 0.25  # [s]: estimate_wait + a solve
    delays, samples = [], set()
    for log, _, _ in flows:
        if not t_k[0] <= log <= t_k[-1] + T_s:
            continue  # before the recorder's first plant sample or after the plant's last one
        k = max(i for i, t in enumerate(t_k) if t <= log)
        assert k not in samples, f"two inlet_flow commands in sample {k}"
        samples.add(k)
        delays.append((log - t_k[k]) / 1e9)
    assert len(delays) >= 4 and all(0.0 <= d <= latency_bound for d in delays), delays
    print(f"realtime: {len(heard)} inlet_flow log times equal to the source timestamps a probe saw; "
          f"inlet_flow - t_k over {len(delays)} samples: {min(delays) * 1e3:.1f} .. {max(delays) * 1e3:.1f} ms")
