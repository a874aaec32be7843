"""Where does the moving-horizon estimator pay off? EKF against MHE variants, offline.

    python -m bench.mhe_study [--out bench] [--windows 2,5,10,20,40] [--mode nmpc]

Each case runs the offline closed loop (:func:`tank_bringup_scripts.closed_loop.run_closed_loop`)
with the NMPC and the same plant, noise and seed, once with the EKF and once with each MHE
variant: window M, arrival cost ``filter`` | ``smoothed``, disturbance bound d_max (0: q_max,
what the valve can make up; or a tight one). Figure of merit: the RMSE of the level estimate
h_hat(t) (the nonlinear design model's, before the sample's control) against the true level
h(t) [mm] over the whole run, and over the samples where the true level is below
``LOW_LEVEL`` (where the bound 0 <= h can be active). Writes ``mhe_study.json`` and
``mhe_study.md``.

Cases: the paper's reference with 5 mm noise; down to 0.05 m with 5 mm noise (the
claim of the issue: MHE within 10 % of the EKF there); down to 0.01 m with 1 cm noise
and 2 cm noise (the level bound active half the time); the paper's reference with inflow disturbance
steps of +-0.01 m^3/s and 5 mm noise (does the window estimate d faster?).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.scenario import library_scenario, paper_scenario
from tank_estimator.filters import load_estimator_tuning
from tank_estimator.mhe import MHESettings
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters

#: Below this true level [m] the level bound of the MHE may be active.
LOW_LEVEL = 0.03
#: A tight disturbance bound [m^3/s] (the disturbance cases stay within +-0.01).
TIGHT_D_MAX = 0.02
DEFAULT_OUT = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Case:
    name: str
    description: str
    scenario: object


def cases() -> list[Case]:
    paper = paper_scenario()
    def down(level: float) -> ReferenceProfile:
        return ReferenceProfile([0.0, 50.0], [0.4, level])

    disturbance = library_scenario("disturbance")
    return [
        Case("paper_noise5", "paper reference, 5 mm noise", library_scenario("noise")),
        Case("down005_noise5", "0.4 -> 0.05 m at 50 s, 5 mm noise, 300 s",
             paper.with_overrides(initial_level=0.4, reference=down(0.05), duration=300.0, noise_std=0.005, seed=1)),
        Case("down001_noise10", "0.4 -> 0.01 m at 50 s, 1 cm noise, 400 s",
             paper.with_overrides(initial_level=0.4, reference=down(0.01), duration=400.0, noise_std=0.01, seed=1)),
        Case("down001_noise20", "0.4 -> 0.01 m at 50 s, 2 cm noise, 400 s",
             paper.with_overrides(initial_level=0.4, reference=down(0.01), duration=400.0, noise_std=0.02, seed=1)),
        Case("disturbance_noise5", "disturbance steps +-0.01 m^3/s, 5 mm noise",
             disturbance.with_overrides(noise_std=0.005, seed=1)),
    ]


def variants(windows: list[int]) -> list[tuple[str, str, MHESettings | None]]:
    """(label, estimator method, MHE settings) of the EKF and every MHE variant."""
    out = [("ekf", "ekf", None)]
    for window in windows:
        for arrival in ("filter", "smoothed"):
            out.append((f"mhe M={window} {arrival}", "mhe", MHESettings(window=window, arrival=arrival)))
    out.append((f"mhe M=10 filter d_max={TIGHT_D_MAX}", "mhe", MHESettings(window=10, d_max=TIGHT_D_MAX)))
    return out


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else math.nan


def study(windows: list[int], mode: str) -> dict:
    params, settings, tuning = load_tank_parameters(), load_mpc_settings(), load_estimator_tuning()
    results = {}
    for case in cases():
        rows = {}
        for label, method, mhe in variants(windows):
            start = time.perf_counter()
            r = run_closed_loop(mode, case.scenario, params, settings, tuning, estimator=method, mhe=mhe)
            wall = time.perf_counter() - start
            low = r.level < LOW_LEVEL
            rows[label] = {"rmse_mm": 1e3 * rmse(r.level_estimate, r.level),
                           "rmse_low_mm": 1e3 * rmse(r.level_estimate[low], r.level[low]),
                           "low_samples": int(low.sum()), "iae_m_s": float(np.sum(np.abs(r.level - r.reference))
                                                                         * params.T_s),
                           "wall_s": wall}
        ekf = rows["ekf"]["rmse_mm"]
        for row in rows.values():
            row["vs_ekf"] = row["rmse_mm"] / ekf
        results[case.name] = {"description": case.description, "rows": rows}
    return results


def markdown(results: dict) -> str:
    lines = ["# EKF against MHE variants (offline, NMPC, same plant, noise and seed)", "",
             f"RMSE of the level estimate against the true level; 'low': samples with h < {LOW_LEVEL} m.", ""]
    for name, case in results.items():
        lines += [f"## {name}: {case['description']}", "",
                  "| estimator | RMSE [mm] | vs EKF | RMSE low [mm] (samples) | IAE [m s] |",
                  "|---|---|---|---|---|"]
        for label, row in case["rows"].items():
            lines.append(f"| {label} | {row['rmse_mm']:.3f} | {row['vs_ekf']:.3f} | "
                         f"{row['rmse_low_mm']:.3f} ({row['low_samples']}) | {row['iae_m_s']:.3f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.mhe_study", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--windows", default="2,5,10,20,40")
    parser.add_argument("--mode", default="nmpc")
    args = parser.parse_args(argv)
    results = study([int(w) for w in args.windows.split(",")], args.mode)
    os.makedirs(args.out, exist_ok=True)
    (args.out / "mhe_study.json").write_text(json.dumps(results, indent=2))
    text = markdown(results)
    (args.out / "mhe_study.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
