"""Closed-loop scenarios: the paper's, from ``config/scenario.yaml``, with overrides.

The scenario library: ``config/scenarios/<name>.yaml`` of tank_bringup_scripts, each a ROS
parameter file with the ``scenario.*`` parameters it changes from ``config/scenario.yaml``
(the paper's), loaded after it (``--scenario NAME``). A scenario may schedule the operator's
actions (``scenario.operator.times``, ``.modes``, ``.manual_flows``: mode changes, manual and its
flow; :mod:`tank_mpc.operator`).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tank_mpc.operator import OperatorAction, operator_schedule
from tank_mpc.reference import ReferenceProfile
from tank_plant.model import TankParameters
from tank_plant.params import ParameterFileError, load_config, package_config, require
from tank_plant.simulator import DisturbanceProfile

PACKAGE = "tank_bringup_scripts"
LIBRARY = "scenarios"


@dataclass(frozen=True)
class Scenario:
    """``initial_level`` [m]; ``reference``; ``duration`` [s]; the unmeasured inlet-flow
    disturbance d(t) [m^3/s]: a step of ``disturbance`` at ``disturbance_start`` [s] plus
    the piecewise-constant ``disturbance_profile``; measurement ``noise_std`` [m] with
    ``seed``; ``initial_flow`` [m^3/s] (default: the valve's resting flow,
    :func:`tank_plant.process.resting_flow`); ``plant_parameters``: a ROS parameter file of
    the plant's own tank.* parameters ("": the design model's; a relative name is a file in
    tank_bringup_scripts' config/); ``operator``: scheduled operator actions; ``description``."""

    initial_level: float
    reference: ReferenceProfile
    duration: float
    disturbance: float = 0.0
    disturbance_start: float = 0.0
    noise_std: float = 0.0
    seed: int = 0
    initial_flow: float | None = None
    disturbance_profile: DisturbanceProfile = field(default_factory=DisturbanceProfile)
    plant_parameters: str = ""
    operator: tuple[OperatorAction, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        for name in ("initial_level", "duration", "disturbance", "disturbance_start", "noise_std"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"scenario.{name} must be finite")
        if self.duration <= 0.0:
            raise ValueError(f"scenario.duration must be > 0, got {self.duration}")
        if self.noise_std < 0.0:
            raise ValueError(f"scenario.noise_std must be >= 0, got {self.noise_std}")

    @property
    def total_disturbance(self) -> DisturbanceProfile:
        """d(t) [m^3/s]: ``disturbance`` from ``disturbance_start`` on, plus ``disturbance_profile``."""
        return self.disturbance_profile.plus_step(self.disturbance, self.disturbance_start)

    def disturbance_at(self, t: float) -> float:
        return self.total_disturbance(t)

    def plant_parameters_file(self) -> Path | None:
        """The file of ``plant_parameters``, or None for the design model's."""
        if not self.plant_parameters:
            return None
        path = Path(self.plant_parameters)
        return path if path.is_absolute() else package_config(PACKAGE, self.plant_parameters)

    def samples(self, params: TankParameters) -> int:
        return int(round(self.duration / params.T_s))

    def with_overrides(self, **changes: Any) -> "Scenario":
        return replace(self, **{k: v for k, v in changes.items() if v is not None})


def _optional(values: Mapping[str, Any], name: str, kind: type, default: Any, source: str) -> Any:
    return require(values, name, kind, source) if name in values else default


def scenario_from_mapping(values: Mapping[str, Any], source: str = "parameters") -> Scenario:
    profile = DisturbanceProfile.from_lists(
        _optional(values, "scenario.disturbance_profile.times", list, [], source),
        _optional(values, "scenario.disturbance_profile.values", list, [], source))
    return Scenario(
        initial_level=require(values, "scenario.initial_level", float, source),
        reference=ReferenceProfile(require(values, "scenario.reference_times", list, source),
                                   require(values, "scenario.reference_levels", list, source)),
        duration=require(values, "scenario.duration", float, source),
        disturbance=require(values, "scenario.disturbance", float, source),
        disturbance_start=require(values, "scenario.disturbance_start", float, source),
        noise_std=require(values, "scenario.noise_std", float, source),
        seed=require(values, "scenario.seed", int, source),
        disturbance_profile=profile,
        plant_parameters=_optional(values, "scenario.plant_parameters", str, "", source),
        operator=operator_schedule(*(_optional(values, f"scenario.operator.{name}", list, [], source)
                                     for name in ("times", "modes", "manual_flows"))),
        description=_optional(values, "scenario.description", str, "", source),
    )


def load_scenario(*paths: str | os.PathLike[str]) -> Scenario:
    return load_config(scenario_from_mapping, "tank_bringup_scripts", "scenario.yaml", paths)


def paper_scenario() -> Scenario:
    """The paper's scenario as shipped in ``config/scenario.yaml``."""
    return load_scenario()


def library_directory() -> Path:
    return package_config(PACKAGE, f"{LIBRARY}/paper.yaml").parent


def scenario_names() -> tuple[str, ...]:
    """The scenarios of the library, ``paper`` first."""
    names = sorted(p.stem for p in library_directory().glob("*.yaml"))
    return tuple(sorted(names, key=lambda n: n != "paper"))


def scenario_files(name: str) -> list[str]:
    """The parameter files of the library's scenario ``name``: the paper's, then its own."""
    names = scenario_names()
    if name not in names:
        raise ParameterFileError(f"unknown scenario {name!r}; the library has {', '.join(names)}")
    return [str(package_config(PACKAGE, "scenario.yaml")), str(library_directory() / f"{name}.yaml")]


def library_scenario(name: str) -> Scenario:
    """The library's scenario ``name`` (see the module docstring)."""
    return load_scenario(*scenario_files(name))
