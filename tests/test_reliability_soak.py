"""Soak: the whole stack through the run script in lockstep for hours of plant time, with a
random piecewise-constant reference (a new level every 10 minutes), measurement noise and an
inflow disturbance step. Asserts: the run finishes, every node's memory (RSS) at the end is
within 10 % of its RSS after warm-up, no constraint is violated (inlet flow in [q_min, q_max],
steps within the rate limit per sample, level in [0, h_max]), every sample was solved or handled by
a reported fallback.

Default: 2 h of plant time (3 600 samples, ~2 min). The full 24 h (43 200 samples, ~20 min):
``make soak`` (= ``TANK_SOAK_HOURS=24 pytest -s tests/test_reliability_soak.py``). The numbers
(RSS per node after warm-up and at the end, samples, wall time) are printed (``-s``) and
written to ``soak_<hours>h.json`` in the test's tmp directory.
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time

import numpy as np
import psutil
import pytest
from std_msgs.msg import Float64

from support.limits import DQ_MAX, H_MAX, Q_MAX, Q_MIN, T_S, TOL
from support.probe import Probe
from support.processes import NodeProcess, wait_for
from tank_bringup_scripts.scenario import paper_scenario

pytestmark = [pytest.mark.ros, pytest.mark.slow]

HOURS = float(os.environ.get("TANK_SOAK_HOURS", "2"))
STEP = 600.0  # a new reference level every 10 minutes of plant time
WARMUP = 0.1  # the first 10 % of the samples
GROWTH = 0.10


def test_soak_lockstep(ros_env, tmp_path):
    duration = HOURS * 3600.0
    samples = int(round(duration / T_S))
    rng = np.random.default_rng(20240601)
    times = [STEP * i for i in range(1, int(duration // STEP))]
    levels = [paper_scenario().initial_level] + [round(float(v), 3) for v in rng.uniform(0.3, 1.8, size=len(times))]
    bag = tmp_path / "bag"
    argv = [sys.executable, "-m", "tank_bringup_scripts.run", "--mode", "nmpc", "--clock", "lockstep",
            "--duration", str(duration), "--bag", str(bag), "--domain-id", ros_env["ROS_DOMAIN_ID"], "--quiet",
            "--noise", "0.002", "--seed", "7", "--disturbance", "0.005", "--disturbance-start", str(duration / 3),
            "--timeout", "300"]
    if times:
        argv += ["--step-times", *map(str, times), "--levels", *map(str, levels)]
    run = NodeProcess(argv, ros_env, tmp_path / "run.log")
    probe = Probe(ros_env)
    rss: dict[str, dict[str, float]] = {}
    stop = threading.Event()
    try:
        probe.subscribe("/tank/true_level", Float64)
        wait_for(lambda: probe.count("/tank/true_level") > 0 or not run.alive(), 300, "the run to start")
        t_start = time.monotonic()
        nodes = {}
        for child in psutil.Process(run.pid).children(recursive=True):
            name = next((a for a in child.cmdline() if a.startswith("tank_")), "?").split(".")[-1]
            nodes[name] = child
        nodes["run"] = psutil.Process(run.pid)

        def sample_rss():
            while not stop.is_set():
                k = probe.count("/tank/true_level")
                try:
                    now = {name: p.memory_info().rss / 2**20 for name, p in nodes.items()}
                except psutil.Error:
                    return  # a node is gone: the run is ending
                phase = "warmup" if k < WARMUP * samples else "end"
                if phase == "warmup" or "after_warmup" not in rss:
                    rss["after_warmup"] = now | {"sample": k}
                if k >= WARMUP * samples:
                    rss["end"] = now | {"sample": k}
                stop.wait(0.5)

        sampler = threading.Thread(target=sample_rss, daemon=True)
        sampler.start()
        code = run.wait(timeout=max(600.0, samples * 0.2))
        wall = time.monotonic() - t_start
        stop.set()
        sampler.join(5)
    finally:
        stop.set()
        probe.close()
        run.stop()
    output = run.output()
    assert code == 0, output[-3000:]
    assert "run finished" in output

    from tank_bringup_scripts.bag_io import read_closed_loop, statuses

    result = read_closed_loop(bag, "/tank", T_S)
    controller = [s for s in statuses(bag, "/tank/controller") if "t_s" in s]
    flows, level = result.inlet_flow, result.level
    steps = np.abs(np.diff(np.concatenate(([result.initial_flow], flows))))
    status_counts: dict[str, int] = {}
    for s in controller:
        status_counts[s["status"]] = status_counts.get(s["status"], 0) + 1
    report = {
        "plant_hours": HOURS, "samples_expected": samples, "samples_recorded": len(result.t),
        "wall_s": round(wall, 1), "samples_per_wall_s": round(len(result.t) / wall, 1),
        "rss_mib_after_warmup": {k: round(v, 1) for k, v in rss.get("after_warmup", {}).items()},
        "rss_mib_end": {k: round(v, 1) for k, v in rss.get("end", {}).items()},
        "max_inlet_flow": float(flows.max()), "min_inlet_flow": float(flows.min()),
        "max_step": float(steps.max()), "max_level": float(level.max()), "min_level": float(level.min()),
        "mean_abs_tracking_error_m": float(np.mean(np.abs(level - result.reference))),
        "statuses": status_counts,
    }
    (tmp_path / f"soak_{HOURS:g}h.json").write_text(json.dumps(report, indent=2))
    print("\nsoak:", json.dumps(report, indent=2))

    assert len(result.t) == len(controller) >= samples - 1, report
    assert np.all(np.isfinite(flows)) and Q_MIN - TOL <= flows.min() and flows.max() <= Q_MAX + TOL, report
    assert steps.max() <= DQ_MAX + TOL, report
    assert 0.0 <= level.min() and level.max() <= H_MAX, report
    handled = {"optimal", "fallback: shifted previous plan", "fallback: lmpc", "fallback: hold previous input"}
    assert set(status_counts) <= handled, report
    assert status_counts.get("optimal", 0) >= 0.99 * len(controller), report
    before, after = rss["after_warmup"], rss["end"]
    assert after["sample"] >= 0.95 * samples, report
    grown = {k: (before[k], after[k]) for k in nodes if after[k] > (1.0 + GROWTH) * before[k]}
    assert not grown, f"RSS grew by more than {GROWTH:.0%} [MiB, after warm-up -> end]: {grown}; {report}"
