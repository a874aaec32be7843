r"""The MPC stage cost, written once (SPEC section 3 with the soft level bounds).

Both controllers minimise, over the horizon k = 0..N-1 (SPEC section 3 and
:mod:`tank_mpc.settings`)::

    J = sum_k  l(x_k, r_k, u_k, u_{k-1}, s_{k+1})
    l(x, r, u, u_prev, s) = Q_x*(x - r)^2 + Q_u*(u - u_prev)^2 + rho_1*s + rho_2*s^2

with the level x [m] and its reference r [m], the input u and the previous input
u_prev [m^3/s], and the slack s >= 0 [m] of the level bounds of x_{k+1} (the level
that u_k produces). The weights Q_x [1/m^2], Q_u [1/(m^3/s)^2], rho_1 [1/m] and
rho_2 [1/m^2] are inputs of :data:`STAGE_COST`, so one CasADi function serves any
settings: the NMPC builds its NLP objective from it, the LMPC takes the Hessian P
and the gradient q of its QP from it by automatic differentiation.
"""
from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from tank_mpc.settings import MPCSettings

#: The weights in the order of the ``weights`` input of :data:`STAGE_COST`.
WEIGHT_NAMES = ("Q_x", "Q_u", "rho_1", "rho_2")


def _stage_cost() -> ca.Function:
    x, r, u, u_prev, s = (ca.SX.sym(name) for name in ("x", "r", "u", "u_prev", "s"))
    weights = ca.SX.sym("weights", len(WEIGHT_NAMES))
    Q_x, Q_u, rho_1, rho_2 = ca.vertsplit(weights)
    cost = Q_x * (x - r) ** 2 + Q_u * (u - u_prev) ** 2 + rho_1 * s + rho_2 * s ** 2
    return ca.Function("stage_cost", [x, r, u, u_prev, s, weights], [cost],
                       ["x", "r", "u", "u_prev", "s", "weights"], ["cost"])


#: l(x, r, u, u_prev, s, weights): the stage cost (see the module docstring).
STAGE_COST = _stage_cost()


def weights(settings: MPCSettings) -> np.ndarray:
    """The ``weights`` input of :data:`STAGE_COST` for ``settings``."""
    return np.array([getattr(settings, name) for name in WEIGHT_NAMES], dtype=float)


def horizon_cost(levels: Any, reference: Any, inputs: Any, u_prev: Any, slacks: Any, w: Any) -> Any:
    """J = sum_{k=0}^{N-1} l(x_k, r_k, u_k, u_{k-1}, s_{k+1}) for ``levels`` x_0..x_{N-1},
    ``reference`` r_0..r_{N-1}, ``inputs`` u_0..u_{N-1} (u_{-1} = ``u_prev``) and
    ``slacks`` s_1..s_N (sequences of CasADi scalars or numbers), ``w`` the weights."""
    previous = [u_prev, *inputs[:-1]]
    return sum(STAGE_COST(x, r, u, up, s, w) for x, r, u, up, s in zip(levels, reference, inputs, previous, slacks))
