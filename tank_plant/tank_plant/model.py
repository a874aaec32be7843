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
from typing import Any

import casadi as ca
import numpy as np

from tank_plant.params import load_config, package_config
from tank_plant.table import SettingsTable, setting


@dataclass(frozen=True)
class TankParameters(SettingsTable):
    """Physical parameters of the tank and its sampling (``config/tank.yaml``, read-only in
    every node). The flow ``q_L = k_v*sqrt(h_L)`` is derived (paper, Remark 1), never given."""

    k_v: float = setting("tank.valve_coefficient", "valve coefficient k_v, q_out = k_v*sqrt(h)", "m^2.5/s",
                         minimum=0.0, open_minimum=True, read_only=True)
    h_max: float = setting("tank.height", "tank height h_max; it overflows above", "m",
                           minimum=0.0, open_minimum=True, read_only=True)
    R1: float = setting("tank.radius_top", "radius at the top R1 (h = h_max)", "m",
                        minimum=0.0, open_minimum=True, read_only=True)
    R2: float = setting("tank.radius_bottom", "radius at the bottom R2 (h = 0)", "m",
                        minimum=0.0, open_minimum=True, read_only=True)
    q_min: float = setting("tank.inlet_flow_min", "lower inlet flow bound q_min (a valve cannot pump out)",
                           "m^3/s", minimum=0.0, read_only=True)
    q_max: float = setting("tank.inlet_flow_max", "upper inlet flow bound q_max", "m^3/s", minimum=0.0,
                           read_only=True)
    h_L: float = setting("tank.linearisation_level", "linearisation level h_L (q_L = k_v*sqrt(h_L))", "m",
                         minimum=0.0, open_minimum=True, read_only=True)
    T_s: float = setting("sample_time", "sample time T_s", "s", minimum=0.0, open_minimum=True, read_only=True)

    def __post_init__(self) -> None:
        self.check_table()
        t = self.table()
        if not self.q_min < self.q_max:
            raise ValueError(f"{t['q_min'].name} must be < {t['q_max'].name}, got {self.q_min} >= {self.q_max}")
        if not 0.0 < self.h_L < self.h_max:
            raise ValueError(f"{t['h_L'].name} must lie in (0, {t['h_max'].name}) = (0, {self.h_max}), got {self.h_L}")

    @property
    def q_L(self) -> float:
        """Steady-state inlet flow at the linearisation level [m^3/s]."""
        return steady_state_flow(self.h_L, self)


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
