"""The colcon install as a user has it. The ``colcon_install`` fixture builds the four packages as
the README says (``python -m colcon build`` in a workspace, by the venv's python). Then each test
works in a fresh shell: ``env -i`` with only HOME, PATH=/usr/bin:/bin and the test's DDS
isolation variables, and ``bash -c 'source <ws>/install/setup.bash && ...'``; the test sets no
AMENT_PREFIX_PATH and no PYTHONPATH, so whatever is found is found through what setup.bash sets.
Here the venv plays the part of /opt/ros/jazzy: ``ros2 pkg`` runs with the ROS install's python,
so the look-ups run with the venv activated, the way the README's user has it."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from support.limits import Q_MAX, Q_MIN, T_S
from support.probe import Probe
from support.processes import DOMAIN_VARIABLES, PACKAGES, REPO, Echo, NodeProcess, stop_all, wait_for

pytestmark = pytest.mark.ros

#: Every executable of the four packages (their setup.py console_scripts), as ``ros2 pkg executables`` lists them.
EXECUTABLES = {
    "tank_plant": {"plant", "opcua_bridge"},
    "tank_estimator": {"estimator"},
    "tank_mpc": {"controller", "build_solvers"},
    "tank_bringup_scripts": {"simulate", "run", "report", "compare", "reference_publisher", "recorder", "fleet",
                             "campaign", "live"},
}

#: ``ros2 pkg executables`` (ros2pkg.api.get_executable_paths), ``ros2 pkg prefix`` and the module
#: each package's scripts import, all through ament_index_python, run in the fresh shell.
_ROS2_PKG = r'''
import glob, importlib, json, os, sys
from ament_index_python.packages import get_package_prefix, get_packages_with_prefixes


def get_executable_paths(package_name):
    base_path = os.path.join(get_package_prefix(package_name), "lib", package_name)
    paths = []
    for dirpath, dirnames, filenames in os.walk(base_path):
        dirnames[:] = sorted(d for d in dirnames if d[0] != ".")
        paths += [os.path.join(dirpath, f) for f in sorted(filenames) if os.access(os.path.join(dirpath, f), os.X_OK)]
    return paths


packages = {name: prefix for name, prefix in get_packages_with_prefixes().items() if name.startswith("tank_")}
print(json.dumps({
    "python": sys.executable,
    "AMENT_PREFIX_PATH": os.environ.get("AMENT_PREFIX_PATH", ""),
    "packages": packages,
    "executables": {name: get_executable_paths(name) for name in packages},
    "config": {name: sorted(glob.glob(os.path.join(get_package_prefix(name), "share", name, "config", "**", "*.yaml"),
                                      recursive=True))
               for name in packages},
    "modules": {name: importlib.import_module(name).__file__ for name in packages},
}))
'''


def fresh_shell(script: str, domain: dict[str, str] | None = None) -> list[str]:
    """argv running ``script`` in bash with an empty environment but HOME, PATH=/usr/bin:/bin and
    the ROS domain variables of ``domain`` (a test's ros_env)."""
    variables = {"HOME": os.environ["HOME"], "PATH": "/usr/bin:/bin"}
    if domain is not None:
        variables.update({k: domain[k] for k in (*DOMAIN_VARIABLES, "PYTHONUNBUFFERED")})
    return ["env", "-i", *(f"{k}={v}" for k, v in variables.items()), "bash", "-c", script]


@pytest.fixture(scope="module")
def ros2_pkg(colcon_install, tmp_path_factory) -> dict:
    """What the ament index of a fresh shell says of the four packages (see _ROS2_PKG)."""
    script = tmp_path_factory.mktemp("ros2_pkg") / "ros2_pkg.py"
    script.write_text(_ROS2_PKG)
    venv = colcon_install.python.parent.parent
    command = (f"source {venv}/bin/activate && source {colcon_install.install_base}/setup.bash"
               f" && python {script}")
    proc = subprocess.run(fresh_shell(command), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_fresh_shell_finds_the_four_packages_in_the_ament_index(colcon_install, ros2_pkg):
    install = colcon_install.install_base
    assert ros2_pkg["packages"] == {pkg: str(install / pkg) for pkg in PACKAGES}
    assert sorted(ros2_pkg["AMENT_PREFIX_PATH"].split(":")) == sorted(str(install / pkg) for pkg in PACKAGES)
    for pkg, module in ros2_pkg["modules"].items():
        # the installed copy, not the source tree the dev venv has as an editable install
        assert Path(module).is_relative_to(install / pkg / "lib"), module


def test_fresh_shell_finds_every_executable_as_ros2_pkg_executables_does(colcon_install, ros2_pkg):
    found = {pkg: {Path(p).name for p in paths} for pkg, paths in ros2_pkg["executables"].items()}
    assert found == EXECUTABLES
    for pkg, paths in ros2_pkg["executables"].items():
        for path in map(Path, paths):
            assert path.parent == colcon_install.install_base / pkg / "lib" / pkg
            # the python colcon ran with: the script needs no activated venv
            assert path.read_text().splitlines()[0] == f"#!{colcon_install.python}", path


def test_fresh_shell_finds_the_config_files_under_ros2_pkg_prefix(ros2_pkg):
    for pkg in PACKAGES:
        source_dir = REPO / pkg / "config"
        installed_dir = Path(ros2_pkg["packages"][pkg]) / "share" / pkg / "config"
        sources = sorted(p.relative_to(source_dir) for p in source_dir.rglob("*.yaml"))
        installed = sorted(Path(p).relative_to(installed_dir) for p in ros2_pkg["config"][pkg])
        assert installed == sources != []
        assert [(installed_dir / p).read_bytes() for p in installed] == [(source_dir / p).read_bytes() for p in sources]


def _executable(ros2_pkg: dict, pkg: str, name: str) -> Path:
    """``ros2 run pkg name``: the executable of that name among ``ros2 pkg executables pkg``."""
    (path,) = [Path(p) for p in ros2_pkg["executables"][pkg] if Path(p).name == name]
    return path


def _config(ros2_pkg: dict, pkg: str, name: str) -> Path:
    (path,) = [Path(p) for p in ros2_pkg["config"][pkg] if Path(p).name == name]
    return path


def _run_in_fresh_shell(colcon_install, command: list[Path | str], ros_env: dict, log: Path) -> NodeProcess:
    """``source setup.bash && exec command`` in a fresh shell (exec: the PID is the node's)."""
    script = f"source {colcon_install.install_base}/setup.bash && exec " + " ".join(map(str, command))
    return NodeProcess(fresh_shell(script, ros_env), dict(os.environ), log)


def test_controller_from_a_fresh_shell_publishes(colcon_install, ros2_pkg, ros_env, tmp_path, stop_at_teardown):
    from std_msgs.msg import String

    from tank_plant.ros.names import LATCHED_QOS

    controller = _executable(ros2_pkg, "tank_mpc", "controller")
    params = [_config(ros2_pkg, "tank_plant", "tank.yaml"), _config(ros2_pkg, "tank_mpc", "controller.yaml")]
    client = Probe(ros_env)
    try:
        modes: list[str] = []
        client.subscribe("/tank/controller_mode", String, LATCHED_QOS, callback=lambda m: modes.append(m.data))
        process = _run_in_fresh_shell(colcon_install, [controller, "--ros-args", "--params-file", params[0],
                                                       "--params-file", params[1]], ros_env, tmp_path / "controller.log")
        stop_at_teardown.append(process)
        wait_for(lambda: modes or not process.alive(), 60, "the controller's latched controller_mode")
        assert modes == ["nmpc"], process.output()
        assert process.alive(), process.output()
        cmdline = open(f"/proc/{process.pid}/cmdline").read().split("\0")
        assert cmdline[:2] == [str(colcon_install.python), str(controller)]
        assert process.stop() == 0, process.output()
    finally:
        client.close()


def test_the_installed_nodes_close_the_loop(colcon_install, ros2_pkg, ros_env, tmp_path, stop_at_teardown):
    """controller, estimator and a lockstep plant stopping after 10 samples, each started from a fresh
    shell as ``ros2 run`` starts it: 10 commands on /tank/inlet_flow, within the input bounds."""
    echo = Echo(["/tank/inlet_flow:std_msgs/msg/Float64"], ros_env, tmp_path / "echo.log")
    stop_at_teardown.append(echo)
    wait_for(echo.ready, 30, "the echo")
    nodes = []
    try:
        for pkg, name in (("tank_mpc", "controller"), ("tank_estimator", "estimator")):
            nodes.append(_run_in_fresh_shell(colcon_install, [_executable(ros2_pkg, pkg, name), "--ros-args", "-p",
                                                              "use_sim_time:=true"], ros_env, tmp_path / f"{name}.log"))
        wait_for(lambda: echo.matched("/tank/inlet_flow") or not nodes[0].alive(), 60, "the controller's publisher")
        assert all(p.alive() for p in nodes), nodes[0].output() + nodes[1].output()
        plant = _run_in_fresh_shell(colcon_install, [_executable(ros2_pkg, "tank_plant", "plant"), "--ros-args", "-p",
                                                     "clock_mode:=lockstep", "-p", f"stop_time:={10 * T_S}"],
                                    ros_env, tmp_path / "plant.log")
        nodes.append(plant)
        assert plant.wait(60) == 0, plant.output()
        wait_for(lambda: len(echo.messages("/tank/inlet_flow")) >= 10, 10, "10 commands")
        assert all(p.alive() for p in nodes[:2]), nodes[0].output() + nodes[1].output()
    finally:
        echo.stop()
        stop_all(nodes)
    assert f"stop_time reached at t = {10 * T_S} s after 10 samples" in plant.output()
    flows = [r["data"]["data"] for r in echo.messages("/tank/inlet_flow")]
    assert len(flows) == 10 and all(Q_MIN <= u <= Q_MAX for u in flows), flows


def test_the_installed_compare_finds_the_scenario_library(colcon_install, ros2_pkg, ros_env, tmp_path):
    """``compare --offline`` from a fresh shell: the library scenarios and the mismatch plant file
    come from the install's share/ (the source tree is not on the path)."""
    short = tmp_path / "short.yaml"
    short.write_text("/**:\n  ros__parameters:\n    scenario:\n      duration: 20.0\n")
    out = tmp_path / "out"
    process = _run_in_fresh_shell(colcon_install, [_executable(ros2_pkg, "tank_bringup_scripts", "compare"),
                                                   "--offline", "--scenarios", "bottom", "mismatch", "--modes", "lmpc",
                                                   "--params-file", short, "--out", out], ros_env, tmp_path / "compare.log")
    try:
        assert process.wait(120) == 0, process.output()
    finally:
        process.stop()
    assert set(json.loads((out / "compare.json").read_text())) == {"bottom", "mismatch"}
    markdown = (out / "compare.md").read_text()
    assert "## bottom: 1.6 -> 0.1 -> 0.05 m" in markdown and "## mismatch: paper reference" in markdown
