"""The next run after a crash: the whole stack killed with SIGKILL (the run script and every node
at once, as a power cut of the processes leaves it), then a new run in the same ROS domain, 20
times: each new run starts and its plant moves, and the last one runs to its end. A killed stack
leaves its Fast DDS shared-memory port files behind, held by no process; the run script removes
them at its start (tank_bringup_scripts.shm) and says so.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import psutil
import pytest

from support.processes import NodeProcess, ros_environment, wait_for
from tank_bringup_scripts.shm import SHM, shm_in_use, stale_files

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

KILLS = 20
#: Wall seconds allowed for a run to start and print its first progress lines.
START = 120.0
PROGRESS = "  t = "


def _run(env: dict[str, str], log, duration: float) -> NodeProcess:
    return NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--duration", f"{duration:g}",
                        "--domain-id", env["ROS_DOMAIN_ID"]], env, log, capture=True)


def _dead(process: psutil.Process) -> bool:
    """Exited: gone, or a zombie, which holds no memory and no file any more. (The killed
    nodes' parent, the run script, dies with them, and the init process of this machine
    reaps such orphans only about 1.7 s later: psutil.wait_procs waited for that.)"""
    try:
        return process.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def _kill_whole_stack(run: NodeProcess) -> None:
    """SIGKILL to the run script and all its children at once (no SIGINT reaches them first);
    then the participants' own segments they leave (``fastrtps_<id>``, 0.5 MB each, named after
    no domain) are removed, the port files left for the next run."""
    stack = [psutil.Process(run.pid), *psutil.Process(run.pid).children(recursive=True)]
    segments = {Path(m.path).name for p in stack for m in p.memory_maps()
                if m.path.startswith(f"{SHM}/fastrtps_") and "_port" not in m.path}
    for process in stack:
        process.kill()
    run.process.wait(10)
    wait_for(lambda: all(_dead(p) for p in stack), 10, "every process of the killed stack to exit")
    segments |= {f"{name}_el" for name in segments}
    for name in segments - shm_in_use():
        (SHM / name).unlink(missing_ok=True)


def test_new_run_works_after_kill_9_of_the_whole_stack(tmp_path):
    env = ros_environment()
    domain = int(env["ROS_DOMAIN_ID"])
    left, removed = [], []
    for i in range(KILLS):
        run = _run(env, tmp_path / f"run{i}.log", 1e6)
        wait_for(lambda: sum(line.startswith(PROGRESS) for line in run.lines) >= 2 or not run.alive(), START,
                 f"run {i} (after {i} kills) to make progress")
        assert run.alive(), run.output()[-3000:]
        removed.append(sum(line.startswith("removed ") for line in run.output().splitlines()))
        _kill_whole_stack(run)
        left.append(len(stale_files(domain, os.listdir(SHM), shm_in_use())))
    last = _run(env, tmp_path / "last.log", 60.0)
    assert last.wait(START) == 0, last.output()[-3000:]
    assert "run finished" in last.output()
    print(f"stale shared-memory files after each kill: {left}; runs that removed some: {sum(removed[1:])} "
          f"of {KILLS - 1}")
    assert all(n > 0 for n in left), left  # every kill left files that no process held ...
    assert all(removed[1:]), removed  # ... and the next run removed them
