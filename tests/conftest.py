"""Shared pytest fixtures for the tank MPC stack (the helpers they use: tests/support/)."""
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

from support.processes import PACKAGES, REPO


class ColconInstall(NamedTuple):
    workspace: Path  # <ws>, with src/ (a copy of the four packages), build/, install/, log/
    install_base: Path  # <ws>/install
    python: Path  # the interpreter colcon ran with: the installed scripts' shebang


@pytest.fixture(scope="session")
def colcon_install(tmp_path_factory) -> ColconInstall:
    """The README's build, once per session: the four packages copied into <ws>/src, then
    ``python -m colcon build`` in <ws> by this venv's python, as with the venv activated (PATH
    and VIRTUAL_ENV), in an environment with nothing of ROS in it (no AMENT_PREFIX_PATH,
    PYTHONPATH or COLCON_PREFIX_PATH). The scripts colcon installs get this python as their
    shebang, so they find rclpy and the solvers without the venv being active."""
    workspace = tmp_path_factory.mktemp("tank_ws")
    for pkg in PACKAGES:
        shutil.copytree(REPO / pkg, workspace / "src" / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    venv = Path(sys.prefix)
    env = {"HOME": os.environ["HOME"], "PATH": f"{venv / 'bin'}:/usr/bin:/bin", "VIRTUAL_ENV": str(venv)}
    proc = subprocess.run([sys.executable, "-m", "colcon", "build"], cwd=workspace, env=env, capture_output=True,
                          text=True, timeout=600)
    if proc.returncode != 0:
        pytest.fail(f"colcon build failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return ColconInstall(workspace, workspace / "install", Path(sys.executable))


@pytest.fixture
def ros_env():
    """A fresh ROS domain for the test: the environment for its child processes."""
    from support.processes import ros_environment

    return ros_environment()


@pytest.fixture
def stop_at_teardown():
    """A list to append started NodeProcess objects to: each still running at the end of the
    test is stopped (SIGINT, then SIGKILL), even when the test failed half-way."""
    from support.processes import stop_all

    processes = []
    yield processes
    stop_all(processes)


@pytest.fixture(scope="session")
def offline_paper():
    """The paper's scenario in the offline closed loop, each mode once per session: shared by
    the core tests and the ROS tests that compare with it."""
    from tank_bringup_scripts.closed_loop import run_closed_loop
    from tank_bringup_scripts.scenario import paper_scenario
    from tank_estimator.filters import load_estimator_tuning
    from tank_mpc.settings import load_mpc_settings
    from tank_plant.model import load_tank_parameters
    from support.limits import PAPER_MODES as MODES

    params, settings, tuning = load_tank_parameters(), load_mpc_settings(), load_estimator_tuning()
    return {mode: run_closed_loop(mode, paper_scenario(), params, settings, tuning) for mode in MODES}


@pytest.fixture(scope="session")
def lockstep_runs(tmp_path_factory):
    """The paper's scenario through the run script in lockstep, each mode twice, once per
    session: {mode: [run, run]} (see support.runs.LockstepRun.finish), each run in its own ROS
    domain, the first of each mode with an echo of every topic. The two modes run at the same
    time (lockstep makes each run's numbers independent of timing)."""
    from support.limits import T_S
    from support.runs import LockstepRun
    from tank_bringup_scripts.scenario import paper_scenario
    from support.limits import PAPER_MODES as MODES

    base = tmp_path_factory.mktemp("lockstep")
    duration = paper_scenario().duration
    samples = round(duration / T_S)
    out = {mode: [] for mode in MODES}
    for i in range(2):
        started = []
        try:
            for mode in MODES:
                started.append(LockstepRun(mode, base / f"{mode}_{i}", duration, echo=(i == 0)))
            for run in started:
                out[run.mode].append(run.finish(samples))
        finally:
            for run in started:
                run.abort()
    print("lockstep wall times: " + ", ".join(f"{m} {r['wall']:.1f} s" for m, rs in out.items() for r in rs))
    return out
