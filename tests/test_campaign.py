"""Campaigns (``python -m tank_bringup_scripts.campaign``): the file's checks, each run equal to
``simulate``'s closed loop bit for bit, results on disk, an interrupted campaign resumed, and a
real Dask cluster: a scheduler here and two workers on two other hosts (network namespaces),
one of them killed mid-campaign.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from support.netns import Hosts, cannot_make_netns
from support.processes import NodeProcess, wait_for
from tank_bringup_scripts.campaign_results import CampaignDirectory, pareto_front
from tank_bringup_scripts.campaign_runner import TIMING_COLUMNS, closed_loop, configuration
from tank_bringup_scripts.campaign_spec import CampaignError, CampaignSpec, perturbed
from tank_bringup_scripts.closed_loop import run_closed_loop

SPREAD = {"k_v": {"uniform": [-20, 20]}, "R2": {"uniform": [-10, 10]}}
#: The campaign of the resume and the distributed tests: 200 LMPC runs of the paper scenario.
CAMPAIGN_200 = """
modes: [lmpc]
runs: 200
seed: 11
plant: {k_v: {uniform: [-20, 20]}, R2: {uniform: [-10, 10]}}
noise: {uniform: [0.0, 0.005]}
"""


def spec(**values) -> CampaignSpec:
    return CampaignSpec.from_mapping({"runs": 3, "seed": 1, **values})


# -- the campaign file ------------------------------------------------------------------------------

@pytest.mark.parametrize("values, message", [
    ({"plant": {"valve_gain": {"uniform": [-1, 1]}}}, "unknown plant parameter 'valve_gain'"),
    ({"plant": {"k_v": {"uniform": [-120, 10]}}}, "plant.k_v reaches -100 % or below"),
    ({"plant": {"k_v": {"uniform": [10, -10]}}}, "uniform needs low <= high"),
    ({"plant": {"k_v": {"normal": [0, -1]}}}, "normal needs std >= 0"),
    ({"plant": {"k_v": {"triangle": [0, 1]}}}, "expected {uniform: [low, high]}"),
    ({"noise": {"uniform": [-0.01, 0.01]}}, "noise must be >= 0 m"),
    ({"modes": ["nmpc", "pid"]}, "unknown 'pid'"),
    ({"scenarios": ["moon"]}, "unknown 'moon'"),
    ({"grid": {"Q_w": [1, 2]}}, "unknown controller setting 'Q_w'"),
    ({"grid": {"N": [10, 0]}}, "grid point {'N': 0}"),
    ({"runs": 0}, "runs must be an integer >= 1"),
    ({"colour": "red"}, "unknown key(s) colour"),
])
def test_a_bad_campaign_file_is_refused_with_its_reason(values, message):
    with pytest.raises(CampaignError) as error:
        spec(**values).expand()
    assert message in str(error.value)


def test_an_impossible_sample_is_refused_before_any_run():
    """k_v ~ normal(0 %, 60 %): some plant draws k_v <= 0; the campaign names that plant."""
    campaign = spec(runs=50, plant={"k_v": {"normal": [0, 60]}})
    factors = [dict(campaign.sample_plant(i)[0])["k_v"] for i in range(50)]
    assert min(factors) <= 0.0  # the draw really holds an impossible plant
    with pytest.raises(CampaignError, match=r"plant \d+: tank.valve_coefficient must be > 0"):
        campaign.expand()


def test_plants_are_common_to_every_mode_and_grid_point_and_independent_of_the_count():
    small = spec(modes=["nmpc", "lmpc"], runs=4, plant=SPREAD, noise={"uniform": [0, 0.005]},
                 grid={"Q_u": [10, 100]}).expand()
    assert len(small) == 2 * 2 * 4 and [r.index for r in small] == list(range(16))
    by_plant = {}
    for run in small:
        by_plant.setdefault(run.plant, set()).add((run.factors, run.noise_std, run.noise_seed))
    assert all(len(v) == 1 for v in by_plant.values())  # the same plant under every mode and grid point
    assert len({next(iter(v)) for v in by_plant.values()}) == 4  # and four different plants
    large = spec(modes=["nmpc"], runs=8, plant=SPREAD, noise={"uniform": [0, 0.005]}).expand()
    assert [(r.factors, r.noise_std, r.noise_seed) for r in large[:4]] == \
           [(r.factors, r.noise_std, r.noise_seed) for r in small if r.mode == "nmpc" and r.settings == (("Q_u", 10),)]
    kv, r2 = (np.array([dict(r.factors)[name] for r in large]) for name in ("k_v", "R2"))
    assert np.all((kv >= 0.8) & (kv <= 1.2) & (r2 >= 0.9) & (r2 <= 1.1)) and np.ptp(kv) > 0.1


@pytest.mark.parametrize("mode", ["nmpc", "lmpc", "ltv"])
def test_a_campaign_run_is_simulates_closed_loop_bit_for_bit(mode):
    """Two plants in a row on one worker's reused (reset) solvers against new ones, as
    ``simulate`` builds them: every flow and level identical."""
    runs = spec(modes=[mode], runs=2, plant=SPREAD, noise={"uniform": [0.001, 0.005]}).expand()
    for run in runs:
        reused, config, settings = closed_loop(run)
        scenario = config.scenario.with_overrides(noise_std=run.noise_std, seed=run.noise_seed)
        fresh = run_closed_loop(mode, scenario, config.params, settings, config.tuning,
                                plant_params=perturbed(config.params, run.factors))
        assert np.array_equal(reused.inlet_flow, fresh.inlet_flow) and np.array_equal(reused.level, fresh.level)
        assert run.noise_std > 0 and reused.level[0] == fresh.level[0]


def test_the_pareto_front_keeps_the_points_nothing_beats():
    points = [(1.0, 5.0), (2.0, 3.0), (3.0, 4.0), (4.0, 1.0), (2.5, 3.0)]
    assert pareto_front(points) == [0, 1, 3]


# -- the command ------------------------------------------------------------------------------------

def campaign(argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tank_bringup_scripts.campaign", *argv], capture_output=True,
                          text=True, timeout=timeout)


def deterministic(path: Path) -> list[dict]:
    """The rows of ``path`` without the columns of the machine's speed."""
    return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in pq.read_table(path).to_pylist()]


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    """The 200-run campaign on the embedded cluster (2 workers): its directory."""
    root = tmp_path_factory.mktemp("campaign")
    (root / "c200.yaml").write_text(CAMPAIGN_200)
    done = campaign([str(root / "c200.yaml"), "--out", str(root / "out"), "--workers", "2"])
    assert done.returncode == 0, done.stderr[-3000:]
    return root


def test_an_embedded_campaign_writes_its_table_summary_and_figures(embedded):
    out = embedded / "out"
    rows = pq.read_table(out / "runs.parquet").to_pylist()
    assert [r["run"] for r in rows] == list(range(200))
    config = configuration("paper")
    first = rows[0]
    assert first["mode"] == "lmpc" and first["violations"] == 0 and first["fallbacks"] == 0
    # the row is the run's metrics: IAE recomputed from the run's own closed loop
    run = spec(modes=["lmpc"], runs=200, seed=11, plant=SPREAD, noise={"uniform": [0.0, 0.005]}).expand()[0]
    result, _, _ = closed_loop(run)
    assert first["iae_m_s"] == pytest.approx(float(np.sum(np.abs(result.reference - result.level))) * config.params.T_s,
                                             rel=1e-12)
    assert first["lowest_level_m"] == float(np.min(result.level))
    iae = np.array([r["iae_m_s"] for r in rows])
    kv = np.array([r["k_v_factor"] for r in rows])
    assert iae.min() > 20.0 and len(set(iae)) == 200 and 0.8 <= kv.min() < kv.max() <= 1.2
    summary = (out / "summary.md").read_text()
    median = f"{np.median(iae):.3f}"
    assert "| paper | lmpc | - | 200 | 0.0% |" in summary and median in summary, summary
    for name in ("iae_distribution.png", "iae_vs_kv.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_input_changes_nothing(tmp_path):
    (tmp_path / "bad.yaml").write_text("runs: 5\nplant: {valve_gain: 3}\n")
    bad = campaign([str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "out1")])
    assert bad.returncode == 2 and "unknown plant parameter 'valve_gain'" in bad.stderr
    (tmp_path / "good.yaml").write_text("runs: 2\nmodes: [lmpc]\n")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    unreachable = campaign([str(tmp_path / "good.yaml"), "--out", str(tmp_path / "out2"),
                            "--scheduler", f"tcp://127.0.0.1:{port}"], timeout=60)
    assert unreachable.returncode == 2 and f"cannot reach the Dask scheduler tcp://127.0.0.1:{port}" in unreachable.stderr
    assert not (tmp_path / "out1").exists() and not (tmp_path / "out2").exists()


def test_a_killed_campaign_resumes_to_the_uninterrupted_table(embedded, tmp_path):
    """SIGKILL to the campaign and its workers once about half the runs are on disk; --resume
    runs the rest: the table equals the uninterrupted campaign's row for row, each run once."""
    out = tmp_path / "out"
    process = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.campaign", str(embedded / "c200.yaml"),
                           "--out", str(out), "--workers", "2", "--batch-size", "5"], dict(os.environ),
                          tmp_path / "campaign.log")
    directory = CampaignDirectory(out, "", 200)
    try:
        wait_for(lambda: (out / "parts").is_dir() and len(list((out / "parts").glob("part-*"))) >= 20, 180,
                 "half of the campaign's batches")
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.process.wait()
    kept = directory.done()
    assert 100 <= len(kept) < 200 and not (out / "runs.parquet").exists()
    again = campaign([str(embedded / "c200.yaml"), "--out", str(out), "--workers", "2", "--resume"])
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"({len(kept)} done, {200 - len(kept)} to do)" in again.stderr
    assert deterministic(out / "runs.parquet") == deterministic(embedded / "out" / "runs.parquet")
    refused = campaign([str(embedded / "c200.yaml"), "--out", str(out)])
    assert refused.returncode == 2 and "holds a campaign already" in refused.stderr


# -- a real cluster over two other hosts -----------------------------------------------------------

SUBNET = "10.216.{}.{}"  # not the TLS tests' subnet: the two may run at once


@pytest.mark.ros
@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
def test_a_dask_cluster_on_two_hosts_gives_the_embedded_table_with_a_worker_killed(embedded, tmp_path):
    """``dask scheduler`` here, one ``dask worker`` in each of two network namespaces (hosts on a
    bridge); the 200-run campaign through --scheduler; one worker SIGKILLed once a third of the
    runs are on disk: the campaign completes on the other, every run exactly once, and the table
    equals the embedded run's."""
    tag, x = os.getpid() % 10000, os.getpid() % 200 + 20
    here = SUBNET.format(x, 254)
    dask = str(Path(sys.executable).parent / "dask")
    with Hosts() as hosts:
        hosts.bridge(f"tcb{tag}", here)
        names = []
        for n in (1, 2):
            names.append(f"tankdask{tag}h{n}")
            hosts.host(names[-1], f"td{tag}h{n}", SUBNET.format(x, n), bridge=f"tcb{tag}")
        with socket.socket() as s:
            s.bind((here, 0))
            port = s.getsockname()[1]
        address = f"tcp://{here}:{port}"
        processes = [NodeProcess([dask, "scheduler", "--host", here, "--port", str(port), "--no-dashboard"],
                                 dict(os.environ), tmp_path / "scheduler.log")]
        try:
            for n, name in enumerate(names, 1):
                processes.append(NodeProcess(
                    [*hosts.exec_prefix(name), dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                     "--no-dashboard", "--host", SUBNET.format(x, n), "--name", f"host{n}"],
                    dict(os.environ), tmp_path / f"worker{n}.log"))
            wait_for(lambda: all("Registered to:" in p.output() for p in processes[1:]), 120,
                     "both workers to register with the scheduler")
            out = tmp_path / "out"
            run = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.campaign", str(embedded / "c200.yaml"),
                               "--out", str(out), "--scheduler", address, "--batch-size", "4"], dict(os.environ),
                              tmp_path / "campaign.log")
            processes.append(run)
            wait_for(lambda: "on 2 workers" in run.output() or not run.alive(), 120, "the campaign's start")
            assert "on 2 workers" in run.output(), run.output()[-3000:]
            wait_for(lambda: (out / "parts").is_dir() and len(list((out / "parts").glob("part-*"))) >= 17, 180,
                     "a third of the runs")
            os.killpg(processes[2].pid, signal.SIGKILL)  # the second host's worker and its nanny
            assert run.wait(240) == 0, run.output()[-3000:]
            rows = pq.read_table(out / "runs.parquet").to_pylist()
            assert sorted(r["run"] for r in rows) == list(range(200))
            assert deterministic(out / "runs.parquet") == deterministic(embedded / "out" / "runs.parquet")
            assert "host1" in processes[1].output() or processes[1].alive()
        finally:
            for process in reversed(processes):
                if process.alive():
                    os.killpg(process.pid, signal.SIGKILL)
                    process.process.wait()
