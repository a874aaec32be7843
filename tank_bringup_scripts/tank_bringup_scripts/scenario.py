"""Closed-loop scenarios: the paper's, from ``config/scenario.yaml``, with overrides."""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from collections.abc import Mapping
from typing import Any

from tank_mpc.reference import ReferenceProfile
from tank_plant.model import TankParameters
from tank_plant.params import load_config, require


@dataclass(frozen=True)
class Scenario:
    """``initial_level`` [m]; ``reference``; ``duration`` [s]; a step of the unmeasured
    inlet-flow ``disturbance`` [m^3/s] at ``disturbance_start`` [s]; measurement
    ``noise_std`` [m] with ``seed``; ``initial_flow`` [m^3/s] (default: the valve's resting flow, :func:`tank_plant.process.resting_flow`)."""

    initial_level: float
    reference: ReferenceProfile
    duration: float
    disturbance: float = 0.0
    disturbance_start: float = 0.0
    noise_std: float = 0.0
    seed: int = 0
    initial_flow: float | None = None

    def __post_init__(self) -> None:
        for name in ("initial_level", "duration", "disturbance", "disturbance_start", "noise_std"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"scenario.{name} must be finite")
        if self.duration <= 0.0:
            raise ValueError(f"scenario.duration must be > 0, got {self.duration}")
        if self.noise_std < 0.0:
            raise ValueError(f"scenario.noise_std must be >= 0, got {self.noise_std}")

    def disturbance_at(self, t: float) -> float:
        return self.disturbance if t >= self.disturbance_start else 0.0

    def samples(self, params: TankParameters) -> int:
        return int(round(self.duration / params.T_s))

    def with_overrides(self, **changes: Any) -> "Scenario":
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


def scenario_from_mapping(values: Mapping[str, Any], source: str = "parameters") -> Scenario:
    return Scenario(
        initial_level=require(values, "scenario.initial_level", float, source),
        reference=ReferenceProfile(require(values, "scenario.reference_times", list, source),
                                   require(values, "scenario.reference_levels", list, source)),
        duration=require(values, "scenario.duration", float, source),
        disturbance=require(values, "scenario.disturbance", float, source),
        disturbance_start=require(values, "scenario.disturbance_start", float, source),
        noise_std=require(values, "scenario.noise_std", float, source),
        seed=require(values, "scenario.seed", int, source),
    )


def load_scenario(*paths: str | os.PathLike[str]) -> Scenario:
    return load_config(scenario_from_mapping, "tank_bringup_scripts", "scenario.yaml", paths)


def paper_scenario() -> Scenario:
    """The paper's scenario as shipped in ``config/scenario.yaml``."""
    return load_scenario()
