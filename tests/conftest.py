"""Shared pytest fixtures for the tank MPC stack."""
import os
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

PACKAGES = ('tank_plant', 'tank_estimator', 'tank_mpc', 'tank_bringup_scripts')


def repo_root() -> Path:
    """Top-level directory of the repository."""
    return Path(__file__).resolve().parent.parent


class ColconInstall(NamedTuple):
    install_base: Path
    env: dict  # full environment, as after `source install/setup.bash`


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory) -> ColconInstall:
    """colcon-build the four packages once per session into a temp dir.

    Uses the colcon of the running interpreter's venv, so script shebangs point
    at that same python. Returns the (isolated) install base and an env dict with
    AMENT_PREFIX_PATH, PYTHONPATH and PATH set like `source install/setup.bash`.
    """
    work = tmp_path_factory.mktemp('colcon')
    build_base, install_base, log_base = work / 'build', work / 'install', work / 'log'
    colcon = Path(sys.prefix) / 'bin' / 'colcon'
    cmd = [str(colcon), '--log-base', str(log_base), 'build',
           '--base-paths', *[str(repo_root() / p) for p in PACKAGES],
           '--build-base', str(build_base), '--install-base', str(install_base)]
    proc = subprocess.run(cmd, cwd=work, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        pytest.fail(f'colcon build failed ({proc.returncode}):\n'
                    f'{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}')

    pyver = f'python{sys.version_info.major}.{sys.version_info.minor}'
    prefixes = [str(install_base / p) for p in PACKAGES]
    site = [str(install_base / p / 'lib' / pyver / 'site-packages') for p in PACKAGES]

    def prepend(var, items):
        old = os.environ.get(var)
        return os.pathsep.join(items + ([old] if old else []))

    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = prepend('AMENT_PREFIX_PATH', prefixes)
    env['COLCON_PREFIX_PATH'] = prepend('COLCON_PREFIX_PATH', [str(install_base)])
    env['PYTHONPATH'] = prepend('PYTHONPATH', site)
    env['PATH'] = prepend('PATH', [str(Path(sys.prefix) / 'bin')])
    return ColconInstall(install_base, env)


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
