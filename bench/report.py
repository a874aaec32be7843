"""Targets, machine information and the two outputs: results.json and results.md."""
from __future__ import annotations

import json
import operator
import os
import platform
import sys
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable

from bench.estimators import MHE_RMSE_FACTOR
from tank_plant.modes import MODES

#: Problem set that the targets are stated for (the operating case); the others are reported too.
PRIMARY_SET = "closed_loop"
#: The offline step (bench.run --steps) that measures each section of the results.
STEP_OF = {"figures": "controllers", "solve_stdout": "controllers", "ltv_over_lmpc": "controllers",
           "accuracy": "accuracy", "ratios": "dompc", "estimation": "estimators"}
MS = 1e3
#: Issue 10: the LTV's median solve "near the LMPC's", taken as at most this multiple.
LTV_RATIO_TARGET = 2.0


@dataclass(frozen=True)
class Target:
    """``value(results)`` compared with ``threshold`` by ``op`` ("<=" or ">=" or "==");
    ``primary`` None: primary if the key names the closed loop (:data:`PRIMARY_SET`);
    ``modes``: the controllers the figure needs (None: the one its name starts with)."""

    name: str
    description: str
    section: str  # a key of STEP_OF
    key: str
    field: str
    op: str
    threshold: float
    unit: str = "s"
    primary: bool | None = None
    modes: tuple[str, ...] | None = None

    def needs(self) -> tuple[str, ...]:
        return self.modes if self.modes is not None else (self.name.split("_")[0],)

    def value(self, results: dict[str, Any]) -> float | None:
        entry = results.get(self.section, {}).get(self.key)
        return None if entry is None else entry[self.field]

    def evaluate(self, results: dict[str, Any]) -> dict[str, Any]:
        value = self.value(results)
        ops: dict[str, Callable[[float, float], bool]] = {"<=": operator.le, ">=": operator.ge, "==": operator.eq}
        passed = value is not None and ops[self.op](value, self.threshold)
        primary = self.primary if self.primary is not None else (
            self.key.split(".")[1] == PRIMARY_SET if "." in self.key else True)
        return {"name": self.name, "description": self.description, "value": value, "op": self.op,
                "target": self.threshold, "unit": self.unit, "pass": bool(passed), "primary": primary,
                "source": f"{self.section}.{self.key}.{self.field}"}


def targets() -> list[Target]:
    """The targets of issue 11 (the NMPC fast and right from any state, its closed loop in
    the class of the fastest NMPC codes, >= 25x do-mpc), of issue 10 (the LTV's median solve
    near the LMPC's; the MHE's RMSE within 10 % of the EKF's on the step down to 0.05 m with
    5 mm noise), and the LMPC's of the earlier benchmark (secondary), on every problem set
    that has them."""
    cold = "random cold states (x0 in [0.02, 2] m, u_prev in [0, 0.1], d in [-0.04, 0.04], r in [0.02, 1.98])"
    out = [
        Target("nmpc_median[closed_loop]", "NMPC median solve <= 0.15 ms, paper closed loop, N = 10", "figures",
               "nmpc.closed_loop.wall", "median", "<=", 0.15e-3),
        Target("nmpc_median[random_cold]", f"NMPC median solve <= 0.5 ms, {cold}", "figures",
               "nmpc.random_cold.wall", "median", "<=", 0.5e-3, primary=True),
        Target("nmpc_p99[random_cold]", "NMPC p99 solve <= 1.5 ms, random cold states", "figures",
               "nmpc.random_cold.wall", "p99", "<=", 1.5e-3, primary=True),
        Target("nmpc_max[random_cold]", "NMPC longest solve <= 5 ms, random cold states", "figures",
               "nmpc.random_cold.wall", "max", "<=", 5e-3, primary=True),
        Target("nmpc_stdout", "lines the NMPC prints on stdout while built and solving (qpOASES printed here)",
               "solve_stdout", "nmpc", "lines", "==", 0, unit="count", primary=True),
        Target("nmpc_vs_dompc[closed_loop]", "NMPC >= 25x faster than do-mpc in the same run (median wall ratio)",
               "ratios", "dompc_over_nmpc.closed_loop", "wall_median_ratio", ">=", 25.0, unit="x"),
        Target("nmpc_vs_dompc[random_cold]", "NMPC >= 25x faster than do-mpc, random cold states",
               "ratios", "dompc_over_nmpc.random_cold", "wall_median_ratio", ">=", 25.0, unit="x"),
    ]
    for problem_set in ("closed_loop", "random_cold", "random_warm"):
        out += [
            Target(f"nmpc_converged[{problem_set}]",
                   "NMPC u0 within 1e-6 of IPOPT (tol 1e-12) wherever IPOPT solves (0 violations)",
                   "accuracy", f"nmpc.{problem_set}", "violations", "==", 0, unit="count",
                   primary=problem_set != "random_warm"),
            Target(f"lmpc_median[{problem_set}]", "LMPC median solve <= 0.1 ms (earlier benchmark's target)",
                   "figures", f"lmpc.{problem_set}.wall", "median", "<=", 0.1e-3, primary=False),
        ]
    out += [
        Target("nmpc_median[random_warm]", "NMPC median solve <= 0.5 ms, random states solved in a row",
               "figures", "nmpc.random_warm.wall", "median", "<=", 0.5e-3),
        Target("ltv_vs_lmpc[closed_loop]", "LTV median solve near the LMPC's: median wall ratio LTV/LMPC <= 2, "
               "paper closed loop", "ltv_over_lmpc", "closed_loop", "wall_median_ratio", "<=", LTV_RATIO_TARGET,
               unit="x", primary=True, modes=("ltv", "lmpc")),
        Target("ltv_vs_lmpc[random_cold]", "LTV/LMPC median wall ratio <= 2, random cold states",
               "ltv_over_lmpc", "random_cold", "wall_median_ratio", "<=", LTV_RATIO_TARGET, unit="x",
               primary=False, modes=("ltv", "lmpc")),
        Target("mhe_rmse[bottom_noise]", "MHE's level RMSE within 10 % of the EKF's (ratio MHE/EKF), NMPC, "
               "1.6 -> 0.1 -> 0.05 m with 5 mm noise", "estimation", "bottom_noise", "mhe_over_ekf_rmse", "<=",
               MHE_RMSE_FACTOR, unit="x", primary=True, modes=("nmpc",)),
    ]
    return out


def attach_targets(results: dict[str, Any]) -> None:
    """Evaluate every target into ``results['targets']`` and mark its figure."""
    results["targets"] = []
    from bench import ros_bench

    results["targets"] += ros_bench.targets(results.get("ros", {}))
    config = results["config"]
    modes, steps = config.get("modes", MODES), config.get("steps", list(STEP_OF.values()))
    for target in targets():
        if not set(target.needs()) <= set(modes) or STEP_OF[target.section] not in steps:
            continue  # not measured in this run
        outcome = target.evaluate(results)
        results["targets"].append(outcome)
        entry = results.get(target.section, {}).get(target.key)
        if entry is not None:
            entry.setdefault("targets", {})[target.field if target.section == "figures" else target.name] = {
                "op": target.op, "target": target.threshold, "pass": outcome["pass"]}


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine_info() -> dict[str, Any]:
    return {
        "nproc": os.cpu_count(),
        "usable_cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu": _cpu_model(), "platform": platform.platform(), "python": sys.version.split()[0],
        "versions": {name: _version(name) for name in ("casadi", "osqp", "numpy", "scipy", "do-mpc")},
        "env": {name: os.environ.get(name) for name in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "OMP_NUM_THREADS")},
        "loadavg_start": list(os.getloadavg()),
    }


def write_json(results: dict[str, Any], path: str) -> None:
    with open(path, "w") as handle:
        json.dump(results, handle, indent=2, sort_keys=False)
        handle.write("\n")


# -- Markdown -----------------------------------------------------------------------------------------------

def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value * MS:.3f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"] + \
        ["| " + " | ".join(row) + " |" for row in rows]


def _figure_rows(results: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, fig in results["figures"].items():
        if fig.get("unit") != "s":
            continue
        marks = " ".join(f"{stat}{t['op']}{_ms(t['target'])}:{'PASS' if t['pass'] else 'MISS'}"
                         for stat, t in fig.get("targets", {}).items())
        rows.append([name, str(fig["n"]), _ms(fig["median"]), _ms(fig["p99"]), _ms(fig["max"]),
                     str(fig.get("failures", "")), str(fig.get("ipopt_rescues", "")), marks])
    return rows


def _ltv_rows(results: dict[str, Any]) -> list[list[str]]:
    return [[name, _ms(r["wall_median_s"]), _ms(r["baseline_wall_median_s"]), f"{r['wall_median_ratio']:.2f}",
             f"{r['solver_median_ratio']:.2f}"] for name, r in results.get("ltv_over_lmpc", {}).items()]


def _estimation_rows(results: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, e in results.get("estimation", {}).items():
        ekf, mhe = e["ekf"], e["mhe"]
        rows.append([name, e["description"], str(e["samples"]), f"{ekf['rmse_mm']:.3f}", f"{mhe['rmse_mm']:.3f}",
                     f"{e['mhe_over_ekf_rmse']:.4f}",
                     f"{_ms(ekf['time']['median'])} / {_ms(ekf['time']['p99'])}",
                     f"{_ms(mhe['time']['median'])} / {_ms(mhe['time']['p99'])}",
                     str(mhe["estimator_failures"])])
    return rows


def _rescue_line(results: dict[str, Any]) -> list[str]:
    sets = [(name.split(".")[1], fig) for name, fig in results["figures"].items()
            if name.startswith("nmpc.") and name.endswith(".wall") and "ipopt_rescues" in fig]
    if not sets:
        return []
    return ["NMPC solves that the SQP could not finish from any start and IPOPT rescued (`solver_status` "
            "says \"ipopt rescue\"): " + ", ".join(f"{s} {f['ipopt_rescues']} of {f['n']}" for s, f in sets)
            + "; fallbacks (IPOPT failed too): " + ", ".join(f"{s} {f['failures']}" for s, f in sets) + ".", ""]


def _accuracy_rows(results: dict[str, Any]) -> list[list[str]]:
    return [[name, a["reference"], str(a["n"]), f"{a['max_abs_u0_deviation']:.1e}", str(a["violations"]),
             str(a["failures"]), str(a["reference_failures"])] for name, a in results["accuracy"].items()]


def _ratio_rows(results: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, r in results["ratios"].items():
        no_slack = r["max_abs_u0_difference_no_slack"]
        rows.append([name, str(r["n"]), f"{r['wall_median_ratio']:.1f}", f"{r['solver_median_ratio']:.1f}",
                     f"{r['max_abs_u0_difference']:.1e}", "-" if no_slack is None else f"{no_slack:.1e}",
                     str(r["problems_with_slack"]), str(r["dompc_failures"])])
    return rows


def _scaling_rows(results: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, s in results["scaling"].items():
        cells = [f"{_ms(s['per_N'][str(N)]['median'])} / {_ms(s['per_N'][str(N)]['p99'])}" for N in s["horizons"]]
        fails = sum(s["per_N"][str(N)]["failures"] for N in s["horizons"])
        rows.append([name] + cells + [f"{s['growth_exponent']:.2f}",
                                      ", ".join(f"{e:.2f}" for e in s["local_exponents"]), str(fails)])
    return rows


def _scaling_problems(results: dict[str, Any]) -> str:
    return next(iter(results["scaling"].values()))["problems"] if results["scaling"] else "not run"


def _target_rows(results: dict[str, Any]) -> list[list[str]]:
    rows = []
    for t in results["targets"]:
        scale = MS if t["unit"] == "s" else 1.0
        unit = "ms" if t["unit"] == "s" else t["unit"]
        value = "-" if t["value"] is None else f"{t['value'] * scale:.4g}"
        rows.append([t["name"] + ("" if t["primary"] else " (secondary)"), t["description"],
                     f"{value} {unit}", f"{t['op']} {t['target'] * scale:.4g} {unit}", "PASS" if t["pass"] else "MISS"])
    return rows


def _stdout_lines(results: dict[str, Any]) -> list[str]:
    out = results.get("solver_stdout")
    if not out or not out["lines"]:
        return []
    errors = "; ".join(out["distinct_errors"]) or "none"
    return [f"Solver output on stdout during the offline part (kept out of this report): {out['lines']} lines, "
            f"{out['qpoases_error_lines']} qpOASES error lines ({errors}).", ""]


def _ros_lines(results: dict[str, Any]) -> list[str]:
    ros = results.get("ros", {})
    if ros.get("status") == "not measured":
        return ["ROS part: not measured (no bench/ros_bench.py)."]
    if ros.get("status") == "skipped":
        return ["ROS part: skipped (--skip-ros)."]
    if ros.get("status") == "failed":
        return [f"ROS part: FAILED ({ros['error']})."]
    from bench import ros_bench

    return ros_bench.markdown_lines(ros)


def markdown(results: dict[str, Any]) -> str:
    """The short human-readable report (times in ms)."""
    m = results["machine"]
    v = m["versions"]
    horizons = next(iter(results["scaling"].values()))["horizons"] if results["scaling"] else []
    lines = [
        "# Tank MPC benchmark", "",
        f"Machine: {m['nproc']} CPUs ({m['cpu']}), Python {m['python']}, casadi {v['casadi']}, osqp {v['osqp']}, "
        f"do-mpc {v['do-mpc']}. Offline part took {results['offline_elapsed_s']:.0f} s (whole run "
        f"{results['elapsed_s']:.0f} s); 1-min load average {m['loadavg_start'][0]:.2f} at the start, "
        f"{m['loadavg_after_offline'][0]:.2f} after the offline part (other work on the machine slows and "
        "spreads the times).", "",
        f"NMPC solver of the main figures: `{results['config']['nmpc_solver']}`, N = {results['config']['N']}.", "",
        "Times in ms. `.wall`: perf_counter around `controller.solve()` (do-mpc: `make_step()`); "
        "`.solver`: `MPCSolution.solve_time`, the solver call alone (do-mpc: IPOPT `t_wall_total`). "
        "Targets: the NMPC's closed-loop median, its random-cold-state median, p99 and max, its agreement with "
        "IPOPT, its silence on stdout and its speed-up over do-mpc, and the ROS graph's lockstep, latency and "
        "jitter figures are primary (issue 11); so are the LTV's median against the LMPC's and the MHE's RMSE "
        "against the EKF's (issue 10). The LMPC's solve-time target and the node RSS are the earlier "
        "benchmark's; other problem sets are reported against the targets too (secondary).", "",
        "## Targets", ""] + _table(["target", "what", "value", "target", "result"], _target_rows(results)) + [
        "", "## Solve and update times", ""] + _table(
        ["figure", "n", "median", "p99", "max", "failures", "IPOPT rescues", "targets"], _figure_rows(results)) + [
        "", *_rescue_line(results),
        "## LTV vs LMPC (median wall time of `solve()`, ms)", ""] + _table(
        ["set", "LTV", "LMPC", "ratio wall", "ratio solver"], _ltv_rows(results)) + [
        "", "## Estimators: EKF vs MHE (NMPC closed loop, offline)", "",
        "RMSE of the level estimate the controller uses against the true level over the run; estimation "
        "time per sample: propagate + correct of the nonlinear design model's estimator (the run replayed "
        "through a new estimator, same measurements and estimates), median / p99 ms.", ""] + _table(
        ["case", "scenario", "samples", "RMSE EKF [mm]", "RMSE MHE [mm]", "MHE/EKF", "EKF time [ms]",
         "MHE time [ms]", "MHE failures"], _estimation_rows(results)) + [
        "", "## First move vs tightly converged reference", ""] + _table(
        ["controller.set", "reference", "n", "max abs du0 [m3/s]", "violations (>1e-6 or failed)", "fallbacks",
         "reference failures"], _accuracy_rows(results)) + [
        "", "## do-mpc (IPOPT defaults) vs ours (NMPC)", "",
        "Same Euler model and level floor, cost (lterm + set_rterm), input bounds, rate bounds as hard "
        "set_nl_cons; level bounds soft: set_nl_cons(soft_constraint=True, penalty_term_cons=rho_1) on the "
        "predicted level (linear penalty only, no rho_2 term), reference and disturbance as tvp; closed loop: "
        "do-mpc's own warm start, random: initial guess reset before each.", ""] + _table(
        ["set", "n", "median ratio wall", "median ratio solver", "max abs du0", "max abs du0 w/o slack",
         "problems with slack", "do-mpc failures"], _ratio_rows(results)) + [
        "", f"## Scaling with the horizon ({_scaling_problems(results)}; solver call, median / p99 ms)", ""] + _table(
        ["controller"] + [f"N={N}" for N in horizons] + ["growth exponent", "local exponents", "failures"],
        _scaling_rows(results)) + ["", *_stdout_lines(results), *_ros_lines(results), ""]
    return "\n".join(lines)
