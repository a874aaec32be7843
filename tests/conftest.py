"""Shared pytest fixtures for the tank MPC stack."""
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

from ros_harness import PACKAGES, REPO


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
def ros_env(tmp_path):
    """A fresh ROS domain for the test: the environment for its child processes."""
    from ros_harness import next_domain_id, ros_environment

    return ros_environment(next_domain_id())


@pytest.fixture
def stop_at_teardown():
    """A list to append started NodeProcess objects to: each still running at the end of the
    test is stopped (SIGINT, then SIGKILL), even when the test failed half-way."""
    from ros_harness import stop_all

    processes = []
    yield processes
    stop_all(processes)


def pytest_collection_modifyitems(config, items):
    """Tests that start real node processes depend on DDS discovery and scheduling on a
    shared 2-core machine: each gets one retry (reported as a rerun in the summary), so a
    late-discovered endpoint does not fail CI, while a real defect still fails twice."""
    for item in items:
        if item.get_closest_marker("ros"):
            item.add_marker(pytest.mark.flaky(reruns=1))
