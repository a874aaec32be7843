"""The run script drives the lifecycle nodes itself: they start unconfigured (``autostart:=false``)
and it configures them, then activates them, through their services; a transition that fails
ends the run at once, naming the node, the transition and the state it is left in, with the
node's own reason."""
import re
import sys
import time
from pathlib import Path

import pytest
import yaml

from support.processes import NodeProcess

pytestmark = [pytest.mark.ros]  # a lockstep run: no wall-clock deadline but its generous 60 s


def test_run_reports_a_failed_configure_and_stops(ros_env, tmp_path):
    # passes the controller's start-up checks (a YAML mapping), fails when configure builds the solver
    bad = tmp_path / "bad_solver_option.yaml"
    bad.write_text(yaml.safe_dump({"/**/controller": {"ros__parameters": {"nmpc": {"solver_options": "{bogus_option: 1}"}}}}))
    argv = [sys.executable, "-m", "tank_bringup_scripts.run", "--mode", "nmpc", "--scenario", "paper",
            "--clock", "lockstep", "--duration", "20", "--params-file", str(bad),
            "--domain-id", ros_env["ROS_DOMAIN_ID"], "--quiet"]
    run = NodeProcess(argv, ros_env, tmp_path / "run.log")
    t0 = time.monotonic()
    try:
        code = run.wait(90)
    finally:
        run.stop()
    elapsed = time.monotonic() - t0
    output = run.output()
    print(output[-1500:])
    assert code == 1, output[-3000:]
    assert "run failed: node 'controller': lifecycle transition 'configure' failed (now unconfigured)" in output
    assert "bogus_option" in output  # the controller's reason, from its log
    assert elapsed < 60.0
    logs = Path(re.search(r"node logs: (\S+)", output).group(1))
    # every managed node started unconfigured; the estimator, before the controller in the order, was configured
    estimator = (logs / "estimator.log").read_text()
    assert "estimator ready (unconfigured)" in estimator and "configured: filters built" in estimator
    assert "active:" not in estimator  # nothing is activated before every node is configured
    assert "controller ready (unconfigured)" in (logs / "controller.log").read_text()
