r"""Settings and results shared by both controllers.

Both solve, every sample t, with x_0 = h_hat(t), u_{-1} = u(t - T_s), the
disturbance estimate d held over the horizon and the reference preview
r_k = r(t + k*T_s)::

    min  sum_{k=0}^{N-1} Q_x*(x_k - r_k)^2 + Q_u*(u_k - u_{k-1})^2
         + sum_{k=1}^{N} rho_1*s_k + rho_2*s_k^2
    s.t. x_{k+1} = model(x_k, u_k, d)                 k = 0..N-1
         h_min - s_k <= x_k <= h_max + s_k,  s_k >= 0  k = 1..N
         q_min <= u_k <= q_max
         dq_min <= u_k - u_{k-1} <= dq_max

The level bounds are soft with an exact penalty (rho_1 above every multiplier
of the hard problem), so wherever the hard problem is feasible its solution is
returned; where it is not (say an empty tank drained by a large disturbance)
the least-violating input is. Only u_0 is applied.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from tank_plant.model import TankParameters
from tank_plant.params import load_config, require

SETTING_NAMES = {
    "N": ("mpc.horizon", int),
    "Q_x": ("mpc.weight_tracking", float),
    "Q_u": ("mpc.weight_input_rate", float),
    "dq_min": ("mpc.input_rate_min", float),
    "dq_max": ("mpc.input_rate_max", float),
    "h_min": ("mpc.level_min", float),
    "h_max": ("mpc.level_max", float),
    "rho_1": ("mpc.level_slack_weight_linear", float),
    "rho_2": ("mpc.level_slack_weight_quadratic", float),
    "nmpc_max_iter": ("nmpc.max_iterations", int),
    "nmpc_tol": ("nmpc.tolerance", float),
    "lmpc_max_iter": ("lmpc.max_iterations", int),
    "lmpc_tol": ("lmpc.tolerance", float),
}
#: Settings that parameter files and nodes may leave out (the default applies).
OPTIONAL_SETTING_NAMES = {
    "nmpc_time_budget": ("nmpc.time_budget", float),
}

#: Tolerance with which a returned input may touch its bounds before it is clipped [m^3/s].
BOUND_TOLERANCE = 1e-9


@dataclass(frozen=True)
class MPCSettings:
    """Horizon ``N``, weights ``Q_x`` [1/m^2], ``Q_u`` [1/(m^3/s)^2], rate bounds
    ``dq_min``, ``dq_max`` [m^3/s per sample], level bounds ``h_min``, ``h_max``
    [m], soft-constraint weights ``rho_1`` [1/m], ``rho_2`` [1/m^2], and solver
    limits. Input bounds q_min, q_max come from :class:`TankParameters`.

    ``nmpc_time_budget`` [s] (``nmpc.time_budget``, optional): the longest an NMPC
    solve may take; a solve that cannot finish in it is cut off and the fallback
    applies (see :class:`tank_mpc.nmpc.NMPC`). None (the default) means T_s/2
    (:meth:`time_budget`).
    """

    N: int
    Q_x: float
    Q_u: float
    dq_min: float
    dq_max: float
    h_min: float
    h_max: float
    rho_1: float
    rho_2: float
    nmpc_max_iter: int
    nmpc_tol: float
    lmpc_max_iter: int
    lmpc_tol: float
    nmpc_time_budget: float | None = None

    def __post_init__(self) -> None:
        for attr, (name, kind) in SETTING_NAMES.items():
            value = getattr(self, attr)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if kind is int and int(value) != value:
                raise ValueError(f"{name} must be an integer, got {value!r}")
        if not 1 <= self.N <= 1000:
            raise ValueError(f"mpc.horizon must lie in [1, 1000], got {self.N}")
        for attr in ("Q_x", "Q_u", "rho_1", "rho_2"):
            if getattr(self, attr) < 0.0:
                raise ValueError(f"{SETTING_NAMES[attr][0]} must be >= 0, got {getattr(self, attr)}")
        if self.Q_x == 0.0 and self.Q_u == 0.0:
            raise ValueError("mpc.weight_tracking and mpc.weight_input_rate cannot both be 0")
        if not self.dq_min <= 0.0 <= self.dq_max or self.dq_min == self.dq_max:
            raise ValueError(
                f"mpc.input_rate_min <= 0 <= mpc.input_rate_max with min < max is required "
                f"(holding the input must be allowed), got [{self.dq_min}, {self.dq_max}]"
            )
        if not 0.0 <= self.h_min < self.h_max:
            raise ValueError(f"0 <= mpc.level_min < mpc.level_max is required, got [{self.h_min}, {self.h_max}]")
        for attr in ("nmpc_max_iter", "lmpc_max_iter"):
            if getattr(self, attr) < 1:
                raise ValueError(f"{SETTING_NAMES[attr][0]} must be >= 1, got {getattr(self, attr)}")
        for attr in ("nmpc_tol", "lmpc_tol"):
            if not 0.0 < getattr(self, attr) < 1.0:
                raise ValueError(f"{SETTING_NAMES[attr][0]} must lie in (0, 1), got {getattr(self, attr)}")
        budget = self.nmpc_time_budget
        if budget is not None and (isinstance(budget, bool) or not isinstance(budget, (int, float))
                                   or not math.isfinite(budget) or budget <= 0.0):
            raise ValueError(f"nmpc.time_budget must be a finite number > 0 [s], got {budget!r}")

    def check_against(self, params: TankParameters) -> None:
        """Rules that involve the tank: the level bounds lie inside the tank, the
        NMPC's time budget within one sample."""
        if self.h_max > params.h_max:
            raise ValueError(f"mpc.level_max ({self.h_max}) must be <= tank.height ({params.h_max})")
        if self.nmpc_time_budget is not None and self.nmpc_time_budget > params.T_s:
            raise ValueError(f"nmpc.time_budget ({self.nmpc_time_budget} s) must be <= sample_time ({params.T_s} s)")

    def time_budget(self, params: TankParameters) -> float:
        """The NMPC's time budget [s]: ``nmpc_time_budget``, by default T_s/2."""
        return params.T_s / 2.0 if self.nmpc_time_budget is None else float(self.nmpc_time_budget)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> "MPCSettings":
        fields = {attr: require(values, name, kind, source) for attr, (name, kind) in SETTING_NAMES.items()}
        fields.update({attr: require(values, name, kind, source)
                       for attr, (name, kind) in OPTIONAL_SETTING_NAMES.items() if name in values})
        return cls(**fields)

    def to_mapping(self) -> dict[str, Any]:
        values = {name: getattr(self, attr) for attr, (name, _) in SETTING_NAMES.items()}
        values.update({name: getattr(self, attr) for attr, (name, _) in OPTIONAL_SETTING_NAMES.items()
                       if getattr(self, attr) is not None})
        return values

    def replace(self, **changes: Any) -> "MPCSettings":
        values = {attr: getattr(self, attr) for attr in (*SETTING_NAMES, *OPTIONAL_SETTING_NAMES)}
        values.update(changes)
        return MPCSettings(**values)


def load_mpc_settings(*paths: str | os.PathLike[str]) -> MPCSettings:
    return load_config(MPCSettings.from_mapping, "tank_mpc", "controller.yaml", paths)


@dataclass(frozen=True)
class MPCSolution:
    """Outcome of one sample.

    ``u`` is the input to apply [m^3/s]; it is always finite and within the input
    and rate bounds, also when the solver failed (``success`` False), in which
    case ``status`` says which fallback produced it. ``levels`` (N+1) and
    ``inputs`` (N) are the predicted trajectories.
    """

    u: float
    success: bool
    status: str
    solver_status: str
    iterations: int
    cost: float
    solve_time: float
    levels: np.ndarray = field(repr=False)
    inputs: np.ndarray = field(repr=False)


def feasible_interval(u_prev: float, params: TankParameters, settings: MPCSettings) -> tuple[float, float]:
    """The inputs allowed now: [q_min, q_max] intersected with u_prev + [dq_min, dq_max]."""
    lo = max(params.q_min, u_prev + settings.dq_min)
    hi = min(params.q_max, u_prev + settings.dq_max)
    return lo, hi


def safe_input(candidate: float, u_prev: float, params: TankParameters, settings: MPCSettings) -> float:
    """``candidate`` clipped into :func:`feasible_interval`; a non-finite candidate holds ``u_prev``."""
    lo, hi = feasible_interval(u_prev, params, settings)
    if not math.isfinite(candidate):
        candidate = u_prev
    return min(max(candidate, lo), hi)


def check_inputs(x0: float, u_prev: float, d: float, reference: Any, params: TankParameters, N: int) -> tuple[float, float, float, np.ndarray]:
    """Validate one sample's data at the API boundary.

    Returns (x0 clipped into [0, h_max], u_prev clipped into [q_min, q_max], d,
    reference preview of length N). Non-finite numbers raise ValueError.
    """
    for name, value in (("level estimate x0", x0), ("previous input u_prev", u_prev), ("disturbance estimate d", d)):
        if not isinstance(value, (int, float, np.floating)) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    r = np.atleast_1d(np.asarray(reference, dtype=float))
    if r.size == 1:
        r = np.full(N, float(r[0]))
    if r.shape != (N,):
        raise ValueError(f"reference preview must be a scalar or have N = {N} values, got shape {r.shape}")
    if not np.isfinite(r).all():
        raise ValueError("reference preview must be finite")
    x0 = min(max(float(x0), 0.0), params.h_max)
    u_prev = min(max(float(u_prev), params.q_min), params.q_max)
    return x0, u_prev, float(d), r
