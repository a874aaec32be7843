"""The benchmark's pure logic (no solver runs, no ROS): deadline counting, time ratios,
IPOPT rescue counts, targets and which of them a run measured."""
import math

import pytest

from bench.report import Target, attach_targets, targets
from bench.scaling import growth_exponent, local_exponents
from bench.timing import RESCUE_STATUS, SolveRecord, median_ratios, summary
from tank_bringup_scripts.latency import judge_latencies


def test_loop_latencies_take_the_first_flow_within_the_window_and_count_the_rest_missed():
    levels = [0.0, 1.0, 2.0]
    flows = [0.003, 0.004, 1.2, 2.06]  # the third level's flow comes after the 0.05 s window
    latencies, missed = judge_latencies(levels, flows, deadline=0.05, horizon=0.05)
    assert latencies == pytest.approx([0.003])
    assert [t for t, _ in missed] == [1.0, 2.0]
    latencies, missed = judge_latencies(levels, flows, deadline=0.05, horizon=0.5)  # the fleet's: late, recorded
    assert latencies == pytest.approx([0.003, 0.2, 0.06])
    assert [(t, what) for t, what in missed] == [(1.0, "flow 0.200 s after the level"), (2.0, "flow 0.060 s after the level")]


def test_median_ratios_of_two_records():
    fast = SolveRecord(wall=[1e-4, 2e-4, 3e-4], solver=[1e-4, 1e-4, 1e-4])
    slow = SolveRecord(wall=[3e-4, 4e-4, 5e-4], solver=[2e-4, 2e-4, 2e-4])
    r = median_ratios(slow, fast)
    assert r["wall_median_ratio"] == pytest.approx(2.0)
    assert r["solver_median_ratio"] == pytest.approx(2.0)
    assert (r["wall_median_s"], r["baseline_wall_median_s"]) == pytest.approx((4e-4, 2e-4))


def test_rescues_are_counted_from_the_solver_status_and_kept_by_extend():
    record = SolveRecord(status=["converged (compiled sqp)", f"converged ({RESCUE_STATUS} of the compiled sqp)"])
    record.extend(SolveRecord(status=[f"converged ({RESCUE_STATUS} of the in-process sqp)"]))
    assert record.rescues == 2


def test_growth_exponents_of_a_cubic():
    horizons = [10, 20, 40]
    times = [n ** 3 * 1e-9 for n in horizons]
    assert growth_exponent(horizons, times) == pytest.approx(3.0)
    assert local_exponents(horizons, times) == pytest.approx([3.0, 3.0])


def test_target_evaluation_and_the_modes_it_needs():
    results = {"ltv_over_lmpc": {"closed_loop": {"wall_median_ratio": 1.5}}}
    target = Target("ltv_vs_lmpc[closed_loop]", "", "ltv_over_lmpc", "closed_loop", "wall_median_ratio", "<=", 2.0,
                    unit="x", modes=("ltv", "lmpc"))
    assert target.evaluate(results)["pass"]
    assert target.needs() == ("ltv", "lmpc")
    assert Target("nmpc_x", "", "figures", "nmpc.closed_loop.wall", "median", "<=", 1.0).needs() == ("nmpc",)
    assert not Target("a_b", "", "figures", "missing", "median", "<=", 1.0).evaluate(results)["pass"]


def test_attach_targets_only_evaluates_what_the_run_measured():
    fig = summary([1e-4, 1e-4], failures=0)
    results = {"config": {"modes": ["nmpc"], "steps": ["controllers"]},
               "figures": {"nmpc.closed_loop.wall": fig}, "ros": {"status": "skipped"}}
    attach_targets(results)
    names = {t["name"] for t in results["targets"]}
    assert "nmpc_median[closed_loop]" in names
    assert not any(name.startswith(("lmpc", "ltv", "mhe")) for name in names)  # modes not run
    assert not any(name.startswith("nmpc_converged") for name in names)  # accuracy step not run
    assert fig["targets"]["median"]["pass"]
    assert {t.name for t in targets()} >= {"nmpc_max[random_cold]", "ltv_vs_lmpc[closed_loop]",
                                          "mhe_rmse[bottom_noise]"}
    assert all(math.isfinite(t.threshold) for t in targets())


def test_opcua_loop_targets_fail_on_a_missed_flow_or_a_slow_p99():
    from bench.opcua_bench import OPCUA_P99_TARGET, target

    def outcome(missed, p99):
        run = {"duration_s": 600.0, "missed_flows": missed, "latency_s": {"p99": p99}}
        return {t["name"]: t["pass"] for t in target(run)}

    assert outcome(0, 0.5 * OPCUA_P99_TARGET) == {"opcua_missed": True, "opcua_latency_p99": True}
    assert outcome(1, 0.5 * OPCUA_P99_TARGET)["opcua_missed"] is False
    assert outcome(0, 1.5 * OPCUA_P99_TARGET)["opcua_latency_p99"] is False
    assert outcome(0, None)["opcua_latency_p99"] is False  # no latency measured: no pass
