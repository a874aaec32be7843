"""The plant's non-lockstep clock modes: real time (one command per sample of wall time) and
the run script with ``--clock accelerated``."""
from __future__ import annotations

import sys
import time

import numpy as np
import pytest

from support.bags import PER_SAMPLE, PLANT_PER_SAMPLE, read_mcap
from support.limits import DQ_MAX, MPC, Q_MAX, Q_MIN, T_S, TOL
from support.processes import Echo, stop_all, wait_for
from support.runs import run_to_end
from support.stacks import start_composed
from tank_bringup_scripts.closed_loop import ClosedLoopResult
from tank_bringup_scripts.scenario import paper_scenario

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

REALTIME_T_S = 0.5  # the real-time test's sample time [s], shorter than tank.yaml's
WINDOW = 10 * REALTIME_T_S  # wall seconds: 10 samples


def test_realtime_one_command_per_sample(ros_env, tmp_path, stop_at_teardown):
    """Plant clock_mode realtime, the other nodes on wall time (one tank composed in one
    process, T_s = 0.5 s for every node): 10 +- 1 commands in 10 samples' time, each gap
    within T_s/4 of T_s."""
    echo = Echo(["/tank/inlet_flow:std_msgs/msg/Float64", "/tank/state_estimate:sensor_msgs/msg/JointState"],
                ros_env, tmp_path / "echo.log")
    stop_at_teardown.append(echo)
    wait_for(echo.ready, 30, "the echo")
    stack = start_composed(ros_env, tmp_path, clock_mode="realtime", common={"sample_time": REALTIME_T_S})
    try:
        wait_for(lambda: echo.messages("/tank/inlet_flow") or not stack.alive(), 60, "the first command")
        assert stack.alive(), stack.output()[-3000:]
        t0 = echo.messages("/tank/inlet_flow")[0]["wall"]
        # a window from 1 s after the first command: no sample falls near its ends
        wait_for(lambda: time.time() > t0 + 1.0 + WINDOW + 0.5, WINDOW + 10, "the end of the window")
        assert stack.alive(), stack.output()[-3000:]
    finally:
        echo.stop()
        stop_all([stack])
    walls = [r["wall"] for r in echo.messages("/tank/inlet_flow")]
    count = sum(1 for w in walls if t0 + 1.0 <= w < t0 + 1.0 + WINDOW)
    gaps = np.diff(walls)
    print(f"realtime: {count} inlet_flow messages in {WINDOW:.0f} s of wall time; gaps {np.round(gaps, 3).tolist()}")
    assert 9 <= count <= 11
    assert np.all(np.abs(gaps - REALTIME_T_S) < REALTIME_T_S / 4), gaps
    flows = [r["data"]["data"] for r in echo.messages("/tank/inlet_flow")]
    assert all(Q_MIN <= u <= Q_MAX for u in flows)


def test_run_script_accelerated(ros_env, tmp_path):
    """``run --clock accelerated --rate 10 --duration 60``: every sample in the CSV, the tank
    at its initial steady state (the paper's h(0), the reference until its first step) from the
    start, the bag stamped by sample."""
    bag, csv = tmp_path / "bag", tmp_path / "run.csv"
    argv = [sys.executable, "-m", "tank_bringup_scripts.run", "--mode", "nmpc", "--scenario", "paper",
            "--clock", "accelerated", "--rate", "10", "--duration", "60", "--bag", str(bag), "--csv", str(csv),
            "--domain-id", ros_env["ROS_DOMAIN_ID"], "--quiet"]
    run_to_end(argv, ros_env, tmp_path / "run.log", timeout=120)
    result = ClosedLoopResult.read_csv(csv)
    print(f"accelerated: samples at t = {result.t.tolist()}; levels {np.round(result.level[:5], 4).tolist()}")
    np.testing.assert_array_equal(result.t, T_S * np.arange(round(60 / T_S)))
    # the preview (N samples: t + (N - 1)*T_s) starts the ramp N - 1 samples ahead of the first step: the level
    # holds until then
    paper = paper_scenario()
    first_step = paper.reference.times[1]
    holding = result.t <= first_step - (MPC.N - 1) * T_S
    assert holding.sum() >= 10 and np.all(np.abs(result.level[holding] - paper.initial_level) < 1e-3), result.level
    assert np.all(np.abs(np.diff(result.inlet_flow)) <= DQ_MAX + TOL)
    # the bag, read as Foxglove reads it, is stamped by sample: the plant's messages of sample k at
    # t_k exactly (published with its /clock), the estimator's and the controller's at t_k plus the
    # loop's latency on the running sim clock, never in the next sample. (At the stop time, 60 s,
    # the plant takes no sample; the controller's sample timer still fires and commands once more.)
    topics = read_mcap(bag)
    T_ns, samples = round(T_S * 1e9), round(60 / T_S)
    for name in PER_SAMPLE:
        stamps = [log for log, _, _ in topics[f"/tank/{name}"]]
        logs = [log for log in stamps if log < samples * T_ns]
        assert len(logs) == samples and len(stamps) - samples <= 1, (name, [t / 1e9 for t in stamps])
        late = [log - k * T_ns for k, log in enumerate(logs)]
        if name in PLANT_PER_SAMPLE:
            assert late == [0] * samples, (name, late)
        else:
            assert all(0 <= d < T_ns // 2 for d in late), (name, late)
