"""The NMPC's design model: the explicit Euler step of SPEC section 2 with the level floored
smoothly where Euler is unstable (below h_s, about 5.6 mm for the paper's tank), so that the
NLP of a nearly empty tank has no kink for the solvers to stall on. Why: docs/nmpc.md."""
from __future__ import annotations

import math
from typing import Any

import casadi as ca

from tank_plant.model import level_rate

def stable_level(params: Any) -> Any:
    """h_s = (T_s*k_v/(4*pi*R2^2))^2 [m]: above it the Euler map of the outflow is stable."""
    return (params.T_s * params.k_v / (4.0 * math.pi * params.R2 ** 2)) ** 2


def design_level(h: Any, params: Any) -> Any:
    """The level seen by sqrt and A(h) in :func:`design_step` [m] (docs/nmpc.md):
    ``h`` above 3/2*h_s, h_s below h_s/2, the C1 quadratic blend between."""
    h_s = stable_level(params)
    low, high = 0.5 * h_s, 1.5 * h_s
    blend = h_s + (h - low) ** 2 / (2.0 * h_s)
    if isinstance(h, (ca.SX, ca.MX)) or isinstance(h_s, (ca.SX, ca.MX)):
        return ca.if_else(h >= high, h, ca.if_else(h <= low, h_s, blend))
    return h if h >= high else (h_s if h <= low else blend)


def design_step(x: Any, u: Any, d: Any, params: Any) -> Any:
    """x+ = x + T_s*(u + d - k_v*sqrt(h(x)))/A(h(x)) [m], h = :func:`design_level`;
    ``params`` a :class:`TankParameters` or its symbolic stand-in."""
    return x + params.T_s * level_rate(design_level(x, params), u + d, params)
