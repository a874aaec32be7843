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
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tank_mpc.solver_options import LMPC_PARAMETER, NMPC_PARAMETER, check_osqp_options, parse_solver_options
from tank_plant.model import TankParameters
from tank_plant.params import load_config
from tank_plant.table import SettingsTable, setting

#: Tolerances of the solvers lie in [TOLERANCE_MIN, TOLERANCE_MAX].
TOLERANCE_MIN, TOLERANCE_MAX = 1e-14, 0.5


@dataclass(frozen=True)
class MPCSettings(SettingsTable):
    """The controllers' settings, one :class:`~tank_plant.table.Setting` per field (ROS name,
    meaning, unit, range: the table from which the controller node's descriptors and the
    checks come). Input bounds q_min, q_max come from :class:`TankParameters`.

    ``nmpc_time_budget`` [s] (``nmpc.time_budget``): the longest an NMPC solve may take; a
    solve that cannot finish in it is cut off and the fallback applies (see
    :class:`tank_mpc.nmpc.NMPC`); 0 (the default) means T_s/2 (:meth:`time_budget`).
    """

    N: int = setting("mpc.horizon", "prediction horizon N", "samples", kind=int, minimum=1, maximum=1000)
    Q_x: float = setting("mpc.weight_tracking", "tracking weight Q_x", "1/m^2", minimum=0.0)
    Q_u: float = setting("mpc.weight_input_rate", "input-rate weight Q_u", "1/(m^3/s)^2", minimum=0.0)
    dq_min: float = setting("mpc.input_rate_min", "lower input-rate bound dq_min", "m^3/s per sample")
    dq_max: float = setting("mpc.input_rate_max", "upper input-rate bound dq_max", "m^3/s per sample")
    h_min: float = setting("mpc.level_min", "lower level bound h_min", "m", minimum=0.0)
    h_max: float = setting("mpc.level_max", "upper level bound h_max (<= tank.height)", "m", minimum=0.0)
    rho_1: float = setting("mpc.level_slack_weight_linear", "linear weight rho_1 of the level slack", "1/m",
                           minimum=0.0)
    rho_2: float = setting("mpc.level_slack_weight_quadratic", "quadratic weight rho_2 of the level slack",
                           "1/m^2", minimum=0.0)
    nmpc_max_iter: int = setting("nmpc.max_iterations", "NMPC iteration limit (capped by the time budget)",
                                 kind=int, minimum=1, maximum=100_000)
    nmpc_tol: float = setting("nmpc.tolerance", "NMPC tolerance of the KKT residuals", minimum=TOLERANCE_MIN,
                              maximum=TOLERANCE_MAX)
    lmpc_max_iter: int = setting("lmpc.max_iterations", "LMPC and LTV-MPC (OSQP) iteration limit", kind=int,
                                 minimum=1, maximum=10_000_000)
    lmpc_tol: float = setting("lmpc.tolerance", "LMPC and LTV-MPC (OSQP) tolerance, before polishing",
                              minimum=TOLERANCE_MIN, maximum=TOLERANCE_MAX)
    nmpc_time_budget: float = setting("nmpc.time_budget", "longest an NMPC solve may take; 0: sample_time/2",
                                      "s", minimum=0.0, default=0.0)
    nmpc_solver_options: str = setting(NMPC_PARAMETER, "CasADi options of the NMPC's solver (the nlpsol plugin of "
                                       "nmpc.solver) over the defaults, a YAML mapping in a string, e.g. "
                                       "\"{max_iter_ls: 5}\"", kind=str, default="{}")
    lmpc_solver_options: str = setting(LMPC_PARAMETER, "OSQP settings of the LMPC and LTV-MPC over the defaults, "
                                       "a YAML mapping in a string, e.g. \"{sigma: 1.0e-7}\"", kind=str, default="{}")

    def __post_init__(self) -> None:
        self.check_table()
        if self.Q_x == 0.0 and self.Q_u == 0.0:
            raise ValueError("mpc.weight_tracking and mpc.weight_input_rate cannot both be 0")
        if not self.dq_min <= 0.0 <= self.dq_max or self.dq_min == self.dq_max:
            raise ValueError(
                f"mpc.input_rate_min <= 0 <= mpc.input_rate_max with min < max is required "
                f"(holding the input must be allowed), got [{self.dq_min}, {self.dq_max}]"
            )
        if not self.h_min < self.h_max:
            raise ValueError(f"0 <= mpc.level_min < mpc.level_max is required, got [{self.h_min}, {self.h_max}]")
        parse_solver_options(self.nmpc_solver_options, NMPC_PARAMETER)  # its names: by the NMPC's solver
        check_osqp_options(parse_solver_options(self.lmpc_solver_options, LMPC_PARAMETER))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> "MPCSettings":
        """As :meth:`SettingsTable.from_mapping`; solver options written as a YAML mapping
        rather than a string (which ROS would drop) are refused."""
        for name in values:
            for parameter in (NMPC_PARAMETER, LMPC_PARAMETER):
                if name.startswith(parameter + "."):
                    raise ValueError(f"{name}: write {parameter} as a YAML mapping in a string, e.g. "
                                     f"{parameter}: \"{{{name.split('.', 2)[2]}: ...}}\" (ROS parameters cannot be "
                                     f"mappings)")
        return super().from_mapping(values, source)

    def check_against(self, params: TankParameters) -> None:
        """Rules that involve the tank: the level bounds lie inside the tank, the
        NMPC's time budget within one sample."""
        if self.h_max > params.h_max:
            raise ValueError(f"mpc.level_max ({self.h_max}) must be <= tank.height ({params.h_max})")
        if self.nmpc_time_budget > params.T_s:
            raise ValueError(f"nmpc.time_budget ({self.nmpc_time_budget} s) must be <= sample_time ({params.T_s} s)")

    def time_budget(self, params: TankParameters) -> float:
        """The NMPC's time budget [s]: ``nmpc_time_budget``, by default (0) T_s/2."""
        return params.T_s / 2.0 if self.nmpc_time_budget == 0.0 else float(self.nmpc_time_budget)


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
