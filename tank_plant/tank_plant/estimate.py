"""The state estimate the estimator hands to the controller (no rclpy).

One estimate per sample: for each design model (:mod:`tank_plant.modes`) its filter's
level [m] and inlet-flow disturbance [m^3/s], and the flow applied over the past sample
[m^3/s] (the controller's u_{-1}). On ROS it travels as a sensor_msgs/JointState whose
``name``/``position`` pairs are :func:`StateEstimate.fields`.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from tank_plant.modes import DESIGN_MODELS

#: Field name of the level and of the disturbance of each design model.
LEVEL_FIELD = "{model}.level"
DISTURBANCE_FIELD = "{model}.disturbance"
APPLIED_FLOW_FIELD = "applied_inlet_flow"


@dataclass(frozen=True)
class StateEstimate:
    """``level`` and ``disturbance`` by design model; ``applied_flow`` None when unknown."""

    level: Mapping[str, float]
    disturbance: Mapping[str, float]
    applied_flow: float | None

    def fields(self) -> list[tuple[str, float]]:
        """(name, value) pairs, each design model's level and disturbance, then the flow."""
        out = []
        for model in DESIGN_MODELS:
            out += [(LEVEL_FIELD.format(model=model), self.level[model]),
                    (DISTURBANCE_FIELD.format(model=model), self.disturbance[model])]
        if self.applied_flow is not None:
            out.append((APPLIED_FLOW_FIELD, self.applied_flow))
        return out

    @classmethod
    def from_fields(cls, pairs: Iterable[tuple[str, float]]) -> "StateEstimate":
        """The estimate of (name, value) pairs; ValueError naming a missing or non-finite field."""
        values = dict(pairs)
        level, disturbance = {}, {}
        for model in DESIGN_MODELS:
            for name, target in ((LEVEL_FIELD.format(model=model), level),
                                 (DISTURBANCE_FIELD.format(model=model), disturbance)):
                value = finite_float(values.get(name))
                if value is None:
                    raise ValueError(f"state estimate without a finite '{name}'")
                target[model] = value
        return cls(level, disturbance, finite_float(values.get(APPLIED_FLOW_FIELD)))


def finite_float(value) -> float | None:
    """``value`` as a float if it is a finite number, else None."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None
