"""The first run solves with the compiled solvers (tank_mpc.compiled), in an empty solver cache
of its own (TANK_MPC_CACHE_DIR): after the setup step (``python -m tank_mpc.build_solvers``,
which ``make setup`` runs) a short lockstep run solves every NMPC sample, the first one
included, with the compiled sqp and compiles nothing itself; without that step the controller
node compiles its solvers in its start-up, before the first sample."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from support.limits import T_S
from support.processes import ros_environment
from support.runs import run_to_end
from tank_bringup_scripts.bag_io import statuses
from tank_mpc.compiled import CACHE_ENV, compiler

pytestmark = [pytest.mark.ros,
              pytest.mark.skipif(compiler() is None, reason="no C compiler: the solvers run in-process")]

DURATION = 20.0  # s of plant time: 10 samples
#: The libraries of the default settings' solvers: the NMPC's sqp function, the LTV's QP data.
LIBRARIES = ("tank_nmpc_sqp-", "ltv_qp_data-")


def _libraries(cache: Path) -> list[str]:
    return sorted(p.name for p in cache.glob("*.so"))


def _lockstep_nmpc(tmp_path: Path, env: dict[str, str]) -> list[dict[str, str]]:
    """A short lockstep run of the NMPC; the controller's sample statuses from its bag."""
    bag = tmp_path / "bag"
    run_to_end([sys.executable, "-m", "tank_bringup_scripts.run", "--mode", "nmpc", "--clock", "lockstep",
                "--duration", str(DURATION), "--bag", str(bag), "--csv", str(tmp_path / "run.csv"), "--quiet",
                "--domain-id", env["ROS_DOMAIN_ID"]], env, tmp_path / "run.log", timeout=120)
    samples = [s for s in statuses(bag, "/tank/controller") if "t_s" in s]
    assert len(samples) == round(DURATION / T_S)
    assert float(samples[0]["t_s"]) == 0.0
    return samples


def _solved_with(samples: list[dict[str, str]]) -> list[str]:
    return [s["solver_status"] for s in samples]


def test_after_the_setup_step_the_first_sample_is_compiled(tmp_path):
    cache = tmp_path / "cache"
    env = ros_environment() | {CACHE_ENV: str(cache)}
    build = run_to_end([sys.executable, "-m", "tank_mpc.build_solvers"], env, tmp_path / "build.log", timeout=300)
    assert "are compiled in" in build.output()
    built = _libraries(cache)
    assert [name.split("-")[0] + "-" for name in built] == sorted(LIBRARIES), built
    solved_with = _solved_with(_lockstep_nmpc(tmp_path, env))
    assert solved_with == ["converged (compiled sqp)"] * len(solved_with), solved_with
    assert _libraries(cache) == built  # the run found every solver in the cache: it compiled none


def test_without_the_setup_step_the_controller_compiles_before_its_first_sample(tmp_path):
    cache = tmp_path / "cache"
    env = ros_environment() | {CACHE_ENV: str(cache)}
    solved_with = _solved_with(_lockstep_nmpc(tmp_path, env))
    assert solved_with == ["converged (compiled sqp)"] * len(solved_with), solved_with
    assert len(_libraries(cache)) == len(LIBRARIES)
