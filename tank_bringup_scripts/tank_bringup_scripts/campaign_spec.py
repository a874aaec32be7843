"""A campaign: many offline closed loops over sampled plants, noises, disturbances and tunings.

A campaign file (YAML) names the controller ``modes``, the library ``scenarios``, the number of
sampled ``runs`` (plants) and a ``seed``; distributions of the plant's parameters in % of their
nominal value (``plant``: ``k_v``, ``R1``, ``R2``, ``h_max``, or their ROS names
``tank.valve_coefficient`` ...), of the measurement ``noise`` [m] and of a constant inflow
``disturbance`` [m^3/s]; and a ``grid`` of controller settings (``N``, ``Q_x``, ``Q_u`` or any
other :class:`~tank_mpc.settings.MPCSettings` field, or its ROS name ``mpc.horizon`` ...). A
distribution is a number (constant), ``{uniform: [low, high]}`` or ``{normal: [mean, std]}``.

:meth:`CampaignSpec.expand` gives every run: the product scenario x grid point x mode x plant.
Plant ``i`` is drawn from its own generator ``numpy.random.default_rng([seed, i])``, so it is
the same plant for every mode and grid point (common random numbers), and the same whatever
``runs`` is. Every sampled plant is checked before any run starts: a k_v <= 0 sample, a
negative noise, an unknown name, all raise :class:`CampaignError` naming what is wrong.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tank_mpc.settings import MPCSettings
from tank_plant.model import TankParameters
from tank_plant.modes import MODES

#: The plant parameters a campaign may vary, by every name it accepts -> the TankParameters field.
PLANT_NAMES = {**{attr: attr for attr in ("k_v", "R1", "R2", "h_max")},
               **{s.name: attr for attr, s in TankParameters.table().items() if attr in ("k_v", "R1", "R2", "h_max")},
               "H": "h_max"}
#: The controller settings a grid may vary, by every name it accepts -> the MPCSettings field.
GRID_NAMES = {**{attr: attr for attr in MPCSettings.table()},
              **{s.name: attr for attr, s in MPCSettings.table().items()}}
KEYS = {"modes", "scenarios", "runs", "seed", "plant", "noise", "disturbance", "grid", "description"}


class CampaignError(ValueError):
    """A campaign file that cannot run, with the reason."""


@dataclass(frozen=True)
class Distribution:
    """``kind`` constant | uniform | normal, with ``a`` (value, low or mean) and ``b`` (high or std)."""

    kind: str
    a: float
    b: float = 0.0

    @classmethod
    def parse(cls, value: Any, what: str) -> "Distribution":
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            distribution = cls("constant", float(value))
        elif isinstance(value, Mapping) and len(value) == 1:
            (kind, args), = value.items()
            if kind not in ("uniform", "normal") or not isinstance(args, list) or len(args) != 2 \
                    or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in args):
                raise CampaignError(f"{what}: expected {{uniform: [low, high]}} or {{normal: [mean, std]}}, "
                                    f"got {value!r}")
            distribution = cls(kind, float(args[0]), float(args[1]))
        else:
            raise CampaignError(f"{what}: expected a number, {{uniform: [low, high]}} or {{normal: [mean, std]}}, "
                                f"got {value!r}")
        if not (math.isfinite(distribution.a) and math.isfinite(distribution.b)):
            raise CampaignError(f"{what}: values must be finite, got {value!r}")
        if distribution.kind == "uniform" and distribution.a > distribution.b:
            raise CampaignError(f"{what}: uniform needs low <= high, got {value!r}")
        if distribution.kind == "normal" and distribution.b < 0.0:
            raise CampaignError(f"{what}: normal needs std >= 0, got {value!r}")
        return distribution

    def draw(self, rng: np.random.Generator) -> float:
        """One sample (a constant draws nothing, so adding one changes no other sample)."""
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        if self.kind == "normal":
            return float(rng.normal(self.a, self.b))
        return self.a

    def as_text(self) -> str:
        return f"{self.a:g}" if self.kind == "constant" else f"{self.kind}({self.a:g}, {self.b:g})"


@dataclass(frozen=True)
class Run:
    """One closed loop of a campaign: its ``index`` in the expansion, ``scenario``, ``mode``,
    ``settings`` changes (field -> value), ``plant`` index and its sampled ``factors`` (field ->
    fraction of nominal: 1.05 is +5 %), ``noise_std`` [m], ``disturbance`` [m^3/s] and
    ``noise_seed``."""

    index: int
    scenario: str
    mode: str
    settings: tuple[tuple[str, float], ...]
    plant: int
    factors: tuple[tuple[str, float], ...]
    noise_std: float
    disturbance: float
    noise_seed: int

    def inputs(self) -> dict[str, Any]:
        """The row columns that say what the run was (see :mod:`tank_bringup_scripts.campaign_runner`)."""
        row: dict[str, Any] = {"run": self.index, "scenario": self.scenario, "mode": self.mode, "plant": self.plant}
        row.update({f"setting_{k}": v for k, v in self.settings})
        row.update({f"{k}_factor": v for k, v in self.factors})
        row.update(noise_std_m=self.noise_std, disturbance_m3s=self.disturbance, noise_seed=self.noise_seed)
        return row


@dataclass(frozen=True)
class CampaignSpec:
    modes: tuple[str, ...]
    scenarios: tuple[str, ...]
    runs: int
    seed: int
    plant: tuple[tuple[str, Distribution], ...] = ()
    noise: Distribution = field(default_factory=lambda: Distribution("constant", 0.0))
    disturbance: Distribution = field(default_factory=lambda: Distribution("constant", 0.0))
    grid: tuple[tuple[str, tuple[float, ...]], ...] = ()
    description: str = ""

    @classmethod
    def from_mapping(cls, values: Any, source: str = "campaign") -> "CampaignSpec":
        from tank_bringup_scripts.scenario import scenario_names
        if not isinstance(values, Mapping):
            raise CampaignError(f"{source}: a campaign is a mapping of {', '.join(sorted(KEYS))}")
        unknown = sorted(set(values) - KEYS)
        if unknown:
            raise CampaignError(f"{source}: unknown key(s) {', '.join(map(str, unknown))}; "
                                f"a campaign has {', '.join(sorted(KEYS))}")
        modes = _names(values.get("modes", ["nmpc"]), MODES, f"{source}: modes")
        scenarios = _names(values.get("scenarios", ["paper"]), scenario_names(), f"{source}: scenarios")
        runs, seed = values.get("runs"), values.get("seed", 0)
        for name, value, low in (("runs", runs, 1), ("seed", seed, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise CampaignError(f"{source}: {name} must be an integer >= {low}, got {value!r}")
        plant = values.get("plant") or {}
        if not isinstance(plant, Mapping):
            raise CampaignError(f"{source}: plant must map parameter names to distributions, got {plant!r}")
        fields: dict[str, Distribution] = {}
        for name, value in plant.items():
            if name not in PLANT_NAMES:
                raise CampaignError(f"{source}: unknown plant parameter {name!r}; it may vary "
                                    f"{', '.join(PLANT_NAMES)}")
            if PLANT_NAMES[name] in fields:
                raise CampaignError(f"{source}: plant parameter {name!r} given twice")
            distribution = Distribution.parse(value, f"{source}: plant.{name} [% of nominal]")
            if distribution.kind != "normal" and distribution.a <= -100.0:  # a is the constant or the low end
                raise CampaignError(f"{source}: plant.{name} reaches -100 % or below ({distribution.as_text()} %): "
                                    f"a parameter must stay > 0")
            fields[PLANT_NAMES[name]] = distribution
        noise = Distribution.parse(values.get("noise", 0.0), f"{source}: noise [m]")
        if noise.kind != "normal" and noise.a < 0.0:
            raise CampaignError(f"{source}: noise must be >= 0 m, got {noise.as_text()}")
        disturbance = Distribution.parse(values.get("disturbance", 0.0), f"{source}: disturbance [m^3/s]")
        grid = values.get("grid") or {}
        if not isinstance(grid, Mapping):
            raise CampaignError(f"{source}: grid must map controller settings to lists of values, got {grid!r}")
        axes: dict[str, tuple[float, ...]] = {}
        for name, levels in grid.items():
            if name not in GRID_NAMES:
                raise CampaignError(f"{source}: unknown controller setting {name!r} in grid; "
                                    f"use one of {', '.join(sorted(a for a in GRID_NAMES if '.' not in a))} "
                                    f"or their ROS names")
            levels = levels if isinstance(levels, list) else [levels]
            if not levels or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels):
                raise CampaignError(f"{source}: grid.{name} must be a non-empty list of numbers, got {levels!r}")
            attr = GRID_NAMES[name]
            if attr in axes:
                raise CampaignError(f"{source}: grid setting {name!r} given twice")
            axes[attr] = tuple(levels)
        description = values.get("description", "")
        spec = cls(modes, scenarios, runs, seed, tuple(sorted(fields.items())), noise, disturbance,
                   tuple(axes.items()), str(description))
        spec.check_grid()
        return spec

    # -- expansion ---------------------------------------------------------------------
    def grid_points(self) -> list[tuple[tuple[str, float], ...]]:
        names = [name for name, _ in self.grid]
        return [tuple(zip(names, values)) for values in itertools.product(*(levels for _, levels in self.grid))]

    def check_grid(self) -> None:
        """Every grid point makes valid settings against the nominal tank (else CampaignError)."""
        from tank_mpc.settings import load_mpc_settings
        from tank_plant.model import load_tank_parameters
        params, settings = load_tank_parameters(), load_mpc_settings()
        for point in self.grid_points():
            try:
                settings.replace(**{k: _kind(settings, k, v) for k, v in point}).check_against(params)
            except (ValueError, TypeError) as exc:
                raise CampaignError(f"grid point {dict(point)}: {exc}") from None

    def sample_plant(self, i: int) -> tuple[tuple[tuple[str, float], ...], float, float, int]:
        """Plant ``i``: its factors, noise [m], disturbance [m^3/s] and noise seed."""
        rng = np.random.default_rng([self.seed, i])
        factors = tuple((name, 1.0 + d.draw(rng) / 100.0) for name, d in self.plant)
        noise, disturbance = self.noise.draw(rng), self.disturbance.draw(rng)
        return factors, noise, disturbance, int(rng.integers(0, 2**31 - 1))

    def expand(self, nominal: TankParameters | None = None) -> list[Run]:
        """Every run, plants checked against ``nominal`` (default: the package's tank.yaml)."""
        from tank_plant.model import load_tank_parameters
        nominal = load_tank_parameters() if nominal is None else nominal
        plants = [self.sample_plant(i) for i in range(self.runs)]
        for i, (factors, noise, _, _) in enumerate(plants):
            if noise < 0.0:
                raise CampaignError(f"plant {i}: its noise sample is {noise:g} m < 0 ({self.noise.as_text()})")
            try:
                perturbed(nominal, factors)
            except ValueError as exc:
                raise CampaignError(f"plant {i}: {exc} (factors {dict(factors)})") from None
        runs, index = [], 0
        for scenario in self.scenarios:
            for point in self.grid_points():
                for mode in self.modes:
                    for i, (factors, noise, disturbance, seed) in enumerate(plants):
                        runs.append(Run(index, scenario, mode, point, i, factors, noise, disturbance, seed))
                        index += 1
        return runs

    def digest(self) -> str:
        """A hash of what the campaign computes (``--resume`` refuses another campaign's results)."""
        text = json.dumps(self.as_dict(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def as_dict(self) -> dict[str, Any]:
        return {"modes": list(self.modes), "scenarios": list(self.scenarios), "runs": self.runs, "seed": self.seed,
                "plant": {k: [d.kind, d.a, d.b] for k, d in self.plant},
                "noise": [self.noise.kind, self.noise.a, self.noise.b],
                "disturbance": [self.disturbance.kind, self.disturbance.a, self.disturbance.b],
                "grid": {k: list(v) for k, v in self.grid}}


def perturbed(nominal: TankParameters, factors: tuple[tuple[str, float], ...]) -> TankParameters:
    """``nominal`` with each named field multiplied by its factor (ValueError if invalid)."""
    return nominal.replace(**{name: getattr(nominal, name) * factor for name, factor in factors})


def settings_with(settings: MPCSettings, point: tuple[tuple[str, float], ...]) -> MPCSettings:
    """``settings`` with a grid point's values (integers where the setting is one)."""
    return settings.replace(**{k: _kind(settings, k, v) for k, v in point})


def _kind(settings: MPCSettings, name: str, value: float) -> Any:
    if settings.table()[name].kind is int:
        if int(value) != value:
            raise CampaignError(f"grid setting {name} must be an integer, got {value!r}")
        return int(value)
    return float(value)


def _names(values: Any, allowed: tuple[str, ...], what: str) -> tuple[str, ...]:
    values = [values] if isinstance(values, str) else values
    if not isinstance(values, list) or not values:
        raise CampaignError(f"{what}: expected a non-empty list, got {values!r}")
    bad = [v for v in values if v not in allowed]
    if bad:
        raise CampaignError(f"{what}: unknown {', '.join(map(repr, bad))}; choose from {', '.join(allowed)}")
    if len(set(values)) != len(values):
        raise CampaignError(f"{what}: a name is given twice in {values!r}")
    return tuple(values)


def load_spec(path: str | Path) -> CampaignSpec:
    """The campaign of YAML file ``path`` (CampaignError with the reason, naming the file)."""
    try:
        values = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise CampaignError(f"{path}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise CampaignError(f"{path}: not YAML: {exc}") from None
    return CampaignSpec.from_mapping(values, str(path))
