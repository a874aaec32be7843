r"""The conical tank: parameters, dynamics, design models.

Continuous dynamics (mass balance, paper eq. 4)::

    dh/dt = (q_in - k_v*sqrt(h)) / A(h),    A(h) = pi*(R2 + (R1 - R2)*h/h_max)^2

with level ``h`` [m], inlet flow ``q_in`` [m^3/s], valve coefficient ``k_v``
[m^2.5/s], tank height ``h_max`` [m], top radius ``R1`` and bottom radius ``R2`` [m].

:func:`level_rate` is written once and works on floats, NumPy arrays and CasADi
symbols. Everything else is derived from it: the explicit Euler design model of
the NMPC (:func:`euler_step`), the linearisation and its zero-order-hold
discretisation used by the LMPC (:func:`linearise`), and the accurate simulator
(:mod:`tank_plant.simulator`).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from tank_plant.params import load_config, package_config, require

#: Parameter names in the ROS parameter files (``tank.yaml``), flattened.
PARAMETER_NAMES = {
    "k_v": "tank.valve_coefficient",
    "h_max": "tank.height",
    "R1": "tank.radius_top",
    "R2": "tank.radius_bottom",
    "q_min": "tank.inlet_flow_min",
    "q_max": "tank.inlet_flow_max",
    "h_L": "tank.linearisation_level",
    "T_s": "sample_time",
}


@dataclass(frozen=True)
class TankParameters:
    """Physical parameters of the tank and its sampling.

    ``k_v`` valve coefficient [m^2.5/s]; ``h_max`` height [m]; ``R1`` top radius,
    ``R2`` bottom radius [m]; ``q_min``, ``q_max`` inlet flow bounds [m^3/s];
    ``h_L`` linearisation level [m]; ``T_s`` sample time [s]. The linearisation
    flow ``q_L = k_v*sqrt(h_L)`` is derived (paper, Remark 1), never given.
    """

    k_v: float
    h_max: float
    R1: float
    R2: float
    q_min: float
    q_max: float
    h_L: float
    T_s: float

    def __post_init__(self) -> None:
        for name in PARAMETER_NAMES:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"{PARAMETER_NAMES[name]} must be a finite number, got {value!r}")
        for name in ("k_v", "h_max", "R1", "R2", "T_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"{PARAMETER_NAMES[name]} must be > 0, got {getattr(self, name)}")
        if self.q_min < 0.0:
            raise ValueError(f"{PARAMETER_NAMES['q_min']} must be >= 0 (a valve cannot pump out), got {self.q_min}")
        if not self.q_min < self.q_max:
            raise ValueError(
                f"{PARAMETER_NAMES['q_min']} must be < {PARAMETER_NAMES['q_max']}, got {self.q_min} >= {self.q_max}"
            )
        if not 0.0 < self.h_L < self.h_max:
            raise ValueError(
                f"{PARAMETER_NAMES['h_L']} must lie in (0, {PARAMETER_NAMES['h_max']}) = (0, {self.h_max}), got {self.h_L}"
            )

    @property
    def q_L(self) -> float:
        """Steady-state inlet flow at the linearisation level [m^3/s]."""
        return steady_state_flow(self.h_L, self)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> "TankParameters":
        """Build from flattened ROS parameter names (see :data:`PARAMETER_NAMES`)."""
        return cls(**{field: require(values, name, float, source) for field, name in PARAMETER_NAMES.items()})

    def to_mapping(self) -> dict[str, float]:
        """The flattened ROS parameter names and values."""
        return {name: getattr(self, field) for field, name in PARAMETER_NAMES.items()}

    def replace(self, **changes: float) -> "TankParameters":
        values = {field: getattr(self, field) for field in PARAMETER_NAMES}
        values.update(changes)
        return TankParameters(**values)


def default_tank_file() -> str:
    return str(package_config("tank_plant", "tank.yaml"))


def load_tank_parameters(*paths: str | os.PathLike[str]) -> TankParameters:
    """Load :class:`TankParameters` from ROS parameter files (default: ``tank.yaml``)."""
    return load_config(TankParameters.from_mapping, "tank_plant", "tank.yaml", paths)


def _is_symbolic(*values: Any) -> bool:
    return any(isinstance(v, (ca.SX, ca.MX, ca.DM)) for v in values)


def _fmax(x: Any, y: float) -> Any:
    return ca.fmax(x, y) if _is_symbolic(x) else np.maximum(x, y)


def _sqrt(x: Any) -> Any:
    return ca.sqrt(x) if _is_symbolic(x) else np.sqrt(x)


def area(h: Any, p: TankParameters) -> Any:
    """Liquid surface area A(h) = pi*(R2 + (R1 - R2)*h/h_max)^2 [m^2]."""
    radius = p.R2 + (p.R1 - p.R2) * h / p.h_max
    return math.pi * radius * radius


def outflow(h: Any, p: TankParameters, level_floor: float = 0.0) -> Any:
    """Valve outflow q_out = k_v*sqrt(max(h, level_floor)) [m^3/s]."""
    return p.k_v * _sqrt(_fmax(h, level_floor))


def level_rate(h: Any, q_in: Any, p: TankParameters, level_floor: float = 0.0) -> Any:
    """dh/dt = (q_in - k_v*sqrt(h)) / A(h) [m/s].

    The level is floored at ``level_floor`` (>= 0) inside the square root and the
    area, so the expression is defined for every real ``h``: the simulator keeps
    ``h`` in [0, h_max] and passes 0; the design model of the controllers passes a
    small positive floor so that neither sqrt(negative) nor its infinite slope at
    0 is ever evaluated, whatever level an optimiser tries.
    """
    h_pos = _fmax(h, level_floor)
    return (q_in - p.k_v * _sqrt(h_pos)) / area(h_pos, p)


#: Floor of the level inside the design model [m]: far below any level of interest,
#: large enough that d sqrt(h)/dh stays finite.
DESIGN_LEVEL_FLOOR = 1e-6


def euler_step(x: Any, u: Any, d: Any, p: TankParameters, T_s: float | None = None) -> Any:
    """Nonlinear design model of the NMPC (explicit Euler, paper eq. 5)::

        x+ = x + T_s*(u + d - k_v*sqrt(x)) / A(x)

    ``x`` level [m], ``u`` inlet flow [m^3/s], ``d`` unmeasured inlet-flow
    disturbance [m^3/s].
    """
    T_s = p.T_s if T_s is None else T_s
    return x + T_s * level_rate(x, u + d, p, DESIGN_LEVEL_FLOOR)


def steady_state_flow(h: Any, p: TankParameters) -> Any:
    """Inlet flow that holds the level ``h`` constant: q = k_v*sqrt(h) [m^3/s]."""
    return outflow(h, p)


def steady_state_level(q: float, p: TankParameters) -> float:
    """Level held by a constant inlet flow ``q``: h = (q/k_v)^2 [m]."""
    return (q / p.k_v) ** 2


@dataclass(frozen=True)
class LinearModel:
    r"""Linear design model in deviation variables around (h_L, q_L).

    Continuous: d(dx)/dt = a*dx + b*(du + d). Zero-order hold with T_s::

        dx+ = a_d*dx + b_d*(du + d),   a_d = exp(a*T_s),   b_d = (a_d - 1)*b/a

    with dx = h - h_L [m], du = q_in - q_L [m^3/s]; ``a`` [1/s], ``b`` [1/m^2],
    ``a_d`` [-], ``b_d`` [s/m^2].
    """

    h_L: float
    q_L: float
    a: float
    b: float
    a_d: float
    b_d: float
    T_s: float

    def step(self, dx: Any, du: Any, d: Any) -> Any:
        return self.a_d * dx + self.b_d * (du + d)


def linearise(p: TankParameters, h_L: float | None = None) -> LinearModel:
    """Linearise :func:`level_rate` at the steady state (h_L, k_v*sqrt(h_L)) by
    automatic differentiation and discretise it exactly (zero-order hold)."""
    h_L = p.h_L if h_L is None else float(h_L)
    if not 0.0 < h_L < p.h_max:
        raise ValueError(f"linearisation level must lie in (0, h_max) = (0, {p.h_max}), got {h_L}")
    q_L = float(steady_state_flow(h_L, p))
    h, q = ca.SX.sym("h"), ca.SX.sym("q")
    rate = level_rate(h, q, p)
    jac = ca.Function("level_rate_jacobian", [h, q], [ca.jacobian(rate, h), ca.jacobian(rate, q)])
    a, b = (float(v) for v in jac(h_L, q_L))
    a_d = math.exp(a * p.T_s)
    b_d = (a_d - 1.0) * b / a
    return LinearModel(h_L=h_L, q_L=q_L, a=a, b=b, a_d=a_d, b_d=b_d, T_s=p.T_s)
