"""The comparison through the ROS 2 graph in lockstep: ``compare`` (without ``--offline``) runs
the ``mismatch`` scenario with a piecewise-constant inflow disturbance through the nodes; the
plant node gets the plant's own tank parameters and the disturbance profile, and the run gives
the offline closed loop's flows and metrics (one 60 s run, ~15 s wall)."""
from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from support.runs import run_to_end
from tank_bringup_scripts.bag_io import read_closed_loop
from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.compare import scenario_configuration

pytestmark = pytest.mark.ros

FLOW_TOLERANCE = 1e-9  # [m^3/s]
SHORT = """/**:
  ros__parameters:
    scenario:
      duration: 60.0
      reference_times: [0.0, 20.0]
      reference_levels: [0.4, 0.6]
      disturbance_profile:
        times: [10.0, 30.0, 44.0]
        values: [0.01, -0.005, 0.0]
"""


def test_compare_through_the_ros_graph_gives_the_offline_closed_loop(tmp_path, ros_env):
    short = tmp_path / "short.yaml"
    short.write_text(SHORT)
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "tank_bringup_scripts.compare", "--scenarios", "mismatch", "--modes", "lmpc",
            "--params-file", str(short), "--domain-id", ros_env["ROS_DOMAIN_ID"], "--out", str(out)]
    run_to_end(argv, ros_env, tmp_path / "compare.log", timeout=120)
    config = scenario_configuration("mismatch", None, [str(short)])
    assert config.plant_params != config.params
    offline = run_closed_loop("lmpc", config.scenario, config.params, config.settings, config.tuning,
                              plant_params=config.plant_params)
    ros = read_closed_loop(out / "bags" / "mismatch_lmpc", "/tank", config.params.T_s)
    assert ros.mode == "lmpc" and len(ros.t) == len(offline.t) == 30
    assert np.max(np.abs(ros.inlet_flow - offline.inlet_flow)) <= FLOW_TOLERANCE
    assert np.max(np.abs(ros.level - offline.level)) <= 1e-9
    # The profile and the plant's parameters reached the plant node: without either the flows differ.
    for other in (config.scenario.with_overrides(disturbance_profile=type(config.scenario.disturbance_profile)()),):
        changed = run_closed_loop("lmpc", other, config.params, config.settings, config.tuning,
                                  plant_params=config.plant_params)
        assert np.max(np.abs(ros.inlet_flow - changed.inlet_flow)) > 1e-3
    design = run_closed_loop("lmpc", config.scenario, config.params, config.settings, config.tuning)
    assert np.max(np.abs(ros.inlet_flow - design.inlet_flow)) > 1e-3
    row = json.loads((out / "compare.json").read_text())["mismatch"]["lmpc"]
    assert row["violations"] == 0 and row["solve_median_ms"] > 0.0
    assert abs(row["IAE_m_s"] - float(np.sum(np.abs(offline.reference - offline.level)) * config.params.T_s)) <= 1e-9
    assert (out / "compare.md").is_file() and (out / "mismatch.png").read_bytes()[:4] == b"\x89PNG"
