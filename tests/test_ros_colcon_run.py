"""The colcon install, used as ``ros2 run`` would: the executables found through the ament
index in ``<prefix>/lib/<package>/``, started with the install's environment, make a working
loop (lockstep plant stopping at 20 s: 10 commands on /tank/inlet_flow)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ros_harness import DOMAIN_VARIABLES, Echo, NodeProcess, stop_all, wait_for

pytestmark = pytest.mark.ros

_FIND = r'''
import json, os, sys
from ament_index_python.packages import get_package_prefix
package, executable = sys.argv[1:]
path = os.path.join(get_package_prefix(package), "lib", package, executable)  # as ros2 run looks it up
print(json.dumps({"path": path, "executable": os.path.isfile(path) and os.access(path, os.X_OK)}))
'''


def ros2_run_path(env: dict, package: str, executable: str) -> Path:
    proc = subprocess.run([sys.executable, "-c", _FIND, package, executable], env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout.strip().splitlines()[-1])
    assert found["executable"], f"{found['path']} is not an executable file"
    return Path(found["path"])


def test_ros2_run_from_colcon_install(colcon_install, ros_env, tmp_path, stop_at_teardown):
    env = dict(colcon_install.env)
    env.update({k: ros_env[k] for k in (*DOMAIN_VARIABLES, "PYTHONUNBUFFERED")})
    exes = {name: ros2_run_path(env, package, name) for package, name in
            (("tank_mpc", "controller"), ("tank_estimator", "estimator"), ("tank_plant", "plant"))}
    for name, path in exes.items():
        assert path == colcon_install.install_base / path.parts[-2] / "lib" / path.parts[-2] / name
    assert exes["controller"].read_text().startswith("#!")

    echo = Echo(["/tank/inlet_flow:std_msgs/msg/Float64"], env, tmp_path / "echo.log")
    stop_at_teardown.append(echo)
    wait_for(echo.ready, 30, "the echo")
    nodes = []
    try:
        for name in ("controller", "estimator"):
            nodes.append(NodeProcess([str(exes[name]), "--ros-args", "-p", "use_sim_time:=true"], env,
                                     tmp_path / f"{name}.log"))
        wait_for(lambda: echo.matched("/tank/inlet_flow") or not nodes[0].alive(), 60, "/tank/controller's publisher")
        assert all(p.alive() for p in nodes), nodes[0].output()
        plant = NodeProcess([str(exes["plant"]), "--ros-args", "-p", "clock_mode:=lockstep", "-p", "stop_time:=20.0"],
                            env, tmp_path / "plant.log")
        nodes.append(plant)
        assert plant.wait(60) == 0, plant.output()
        wait_for(lambda: len(echo.messages("/tank/inlet_flow")) >= 10, 10, "10 commands")
        for p in nodes[:2]:
            assert p.alive(), p.output()
            # the process runs the installed script, not the source tree's module
            assert str(colcon_install.install_base) in " ".join(open(f"/proc/{p.pid}/cmdline").read().split("\0"))
    finally:
        echo.stop()
        stop_all(nodes)
    assert "stop_time reached at t = 20.0 s after 10 samples" in plant.output()
    flows = [r["data"]["data"] for r in echo.messages("/tank/inlet_flow")]
    assert len(flows) == 10 and all(0.0 <= u <= 0.1 for u in flows), flows
    assert os.path.commonpath([str(exes["plant"]), str(colcon_install.install_base)]) == str(colcon_install.install_base)
