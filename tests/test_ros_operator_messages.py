"""What a person running the stack by hand reads: the plant's log while it waits for its
first command and when its fail-safe engages and releases; the run script's progress
lines in real time (sim time, one line per sample, no NaN)."""
from __future__ import annotations

import re
import sys

import pytest
import yaml
from std_msgs.msg import Float64

from support.probe import Probe
from tank_plant.plant_node import WAITING_LOG_PERIOD
from support.processes import NodeProcess, start_node, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

FAST = {"sample_time": 0.2}  # s: a fast real-time loop, so the test takes seconds
#: The plant's WARN while it waits for its first command; group 1: its log stamp [s].
WAITING = re.compile(r"\[WARN\] \[([0-9.]+)\] \[tank\.plant\]: waiting for the first command on /tank/inlet_flow")


def test_plant_logs_waiting_failsafe_engaged_and_released(ros_env, tmp_path, stop_at_teardown):
    plant = start_node("plant", ros_env, tmp_path, params={"clock_mode": "realtime", "command_timeout": 0.5,
                                                            "command_sources": "any", **FAST})
    stop_at_teardown.append(plant)
    wait_for(lambda: "fail-safe engaged" in plant.output(), 30, "the plant's fail-safe log")
    wait_for(lambda: len(WAITING.findall(plant.output())) >= 2, 3 * WAITING_LOG_PERIOD, "the second waiting WARN")
    probe = Probe(ros_env, "commander")
    try:
        publisher = probe.publisher("/tank/inlet_flow", Float64)
        wait_for(lambda: publisher.get_subscription_count() > 0, 30, "the plant's subscription")
        publisher.publish(Float64(data=0.05))
        wait_for(lambda: "fail-safe released" in plant.output(), 10, "the plant's release log")
    finally:
        probe.close()
    plant.stop()
    log = plant.output()
    # throttled: checked every WAITING_CHECK_PERIOD, said once per WAITING_LOG_PERIOD
    stamps = [float(t) for t in WAITING.findall(log)]
    assert len(stamps) >= 2 and all(b - a >= WAITING_LOG_PERIOD - 0.01 for a, b in zip(stamps, stamps[1:])), stamps
    assert re.search(r"\[WARN\].*fail-safe engaged at t = [0-9.]+ s: no valid command on /tank/inlet_flow for 0.5 s", log)
    assert re.search(r"\[WARN\].*fail-safe released at t = [0-9.]+ s: valid command received, valve at 0.05", log)
    assert log.index("waiting for the first command") < log.index("fail-safe engaged") < log.index("fail-safe released")


def test_realtime_progress_one_line_per_sample_in_sim_time(ros_env, tmp_path):
    params = tmp_path / "fast.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": FAST}}))
    run = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--clock", "realtime", "--duration", "4",
                       "--params-file", str(params), "--domain-id", ros_env["ROS_DOMAIN_ID"]],
                      ros_env, tmp_path / "run.log", capture=True)
    try:
        assert run.wait(120) == 0, run.output()[-3000:]
    finally:
        run.stop()
    lines = [line for line in run.lines if line.strip().startswith("t =")]
    assert lines, run.output()[-3000:]
    assert not any("nan" in line.lower() for line in lines), lines
    times = [float(re.match(r"\s*t =\s*([0-9.]+) /", line).group(1)) for line in lines]
    # one line per sample from the first the run script sees (the real-time plant runs from its
    # own start on), none skipped or repeated; sim time t_k, not the wall clock
    assert len(times) >= 5 and all(abs((b - a) - 0.2) < 1e-6 for a, b in zip(times, times[1:])), f"{times}"
    assert all(abs(t / 0.2 - round(t / 0.2)) < 1e-6 for t in times) and times[-1] < 4.0, f"{times}"


@pytest.mark.parametrize("plant_first", [True, False], ids=["plant_status_first", "controller_status_first"])
def test_progress_pairs_each_sample_whichever_status_comes_first(ros_env, monkeypatch, plant_first):
    """The run script's monitor makes one line per sample from the plant's status (t_k, level)
    and the controller's (its flow), in whichever order the two arrive: on a busy machine the
    controller's status of a sample came before the plant's and the sample had no line."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from support.processes import DOMAIN_VARIABLES
    from tank_bringup_scripts.monitor import Monitor

    for name in DOMAIN_VARIABLES:
        monkeypatch.setenv(name, ros_env[name])

    def status(name, **values):
        return DiagnosticArray(status=[DiagnosticStatus(name=name, values=[KeyValue(key=k, value=str(v))
                                                                           for k, v in values.items()])])

    monitor = Monitor("/tank", quiet=True)
    try:
        for k in range(4):
            plant = status("/tank/plant", sim_time_s=0.2 * k, level_m=0.5 + k)
            controller = status("/tank/controller", t_s=100.0 + k, inlet_flow_m3s=0.01 * k)
            for msg in (plant, controller) if plant_first else (controller, plant):
                monitor._on_diagnostics(msg)
            monitor._on_diagnostics(status("/tank/controller", inlet_flow_m3s=1.0))  # not a sample's status
    finally:
        monitor.close()
    assert [(round(s.t, 6), s.level, s.flow) for s in monitor.samples] == \
        [(round(0.2 * k, 6), 0.5 + k, 0.01 * k) for k in range(4)]
