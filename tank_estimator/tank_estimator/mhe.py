r"""Moving-horizon estimator on the disturbance-augmented Euler model (SPEC section 7).

Augmented state z = (h, d): level h [m] and unmeasured inlet-flow disturbance d
[m^3/s]; transition F(z, u) = (euler_step(h, u, d), d) of
:func:`tank_plant.model.euler_step`, measurement y = h + v. At sample t, with the
last M + 1 measurements y_{t-M..t} and inputs u_{t-M..t-1} (fewer at start-up)::

    min  ||z_{t-M} - zbar||^2_{P^-1} + sum_{i=t-M}^{t} (y_i - h_i)^2 / R
           + sum_{i=t-M}^{t-1} w_i' Q_w^-1 w_i
    s.t. z_{i+1} = F(z_i, u_i) + w_i,   h_floor <= h_i <= h_max,   |d_i| <= d_max

with h_floor = :data:`tank_plant.model.DESIGN_LEVEL_FLOOR` (1e-6 m) rather than 0: the
design model floors the level there, so at h = 0 it has a kink (flat below the floor,
slope -T_s*k_v/(2*sqrt(h_floor)*A) above), and IPOPT, with the bound active at h = 0,
ran out of iterations in 33 of 200 samples at 0.01 m with 1 cm noise; with the bound
at the floor, in none. Q_w = diag(q_h, q_d) [m^2, (m^3/s)^2] and R [m^2] the EKF's covariances
(:class:`tank_estimator.filters.EstimatorTuning`). The arrival cost (zbar, P) is
carried by an :class:`~tank_estimator.filters.ExtendedKalmanFilter` run over the
samples that leave the window: when y_{t-M} leaves, that filter is corrected with
it and propagated with u_{t-M}, so it always holds the prediction of z at the
window's first sample given the measurements before it. With ``arrival =
"smoothed"`` the prior mean zbar is instead the previous window's estimate of the
new first sample (z_{t-M+1|t}), the covariance still the filter's.

The NLP is built once with CasADi for the full window of M + 1 samples; every
number that changes is a parameter: the measurements with their weights 1/R (0
for a sample without a measurement), the inputs, the arrival cost, Q_w^-1 and a
flag per stage. At start-up the n < M + 1 samples sit in the last n slots and
the first M + 1 - n stages are identities (z_{i+1} = z_i, w_i fixed to 0), so
the arrival cost lies on the first real sample. Decision variables, per stage
(h_i, d_i, w_h,i, w_d,i) and (h_M, d_M) last, keep the KKT matrices banded. A
zero variance in Q_w fixes that component of w to 0. Each solve is warm-started
from the previous solution shifted by one sample (IPOPT, warm-start initial
point, exact bounds); the status is checked, and on failure the estimate is that
of an EKF run in parallel over all samples (counted in :attr:`failures`).

Start: the window starts from the first measurement, the prior then being
(y(0), d_0) with P_0 unless :meth:`reset` was given a level (SPEC section 4).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tank_estimator.filters import EstimatorTuning, ExtendedKalmanFilter
from tank_plant.model import DESIGN_LEVEL_FLOOR, TankParameters, euler_step
from tank_plant.table import SettingsTable, setting

ARRIVAL_COSTS = ("filter", "smoothed")
#: The largest window the settings accept [samples].
MAX_WINDOW = 200
#: Variables per stage (h_i, d_i, w_h,i, w_d,i) and constraints per stage (two dynamics rows).
STAGE, ROWS = 4, 2


@dataclass(frozen=True)
class MHESettings(SettingsTable):
    """``window`` M [samples]: the window holds the last M + 1 measurements;
    ``d_max`` [m^3/s]: |d| <= d_max (0: the tank's q_max, what the valve can make up);
    ``arrival``: "filter" (the EKF's prediction and covariance) or "smoothed" (the last
    window's estimate with the EKF's covariance); ``max_iter``, ``tol``: IPOPT's limits."""

    window: int = setting("estimator.mhe.window", "MHE window M (the last M + 1 measurements)", "samples",
                          kind=int, minimum=1, maximum=MAX_WINDOW, read_only=True, default=10)
    d_max: float = setting("estimator.mhe.disturbance_max", "MHE bound |d| <= d_max; 0: the tank's q_max",
                           "m^3/s", minimum=0.0, read_only=True, default=0.0)
    arrival: str = setting("estimator.mhe.arrival_cost", "MHE arrival cost: filter | smoothed", kind=str,
                           choices=ARRIVAL_COSTS, read_only=True, default="filter")
    max_iter: int = setting("estimator.mhe.max_iterations", "MHE (IPOPT) iteration limit", kind=int, minimum=1,
                            read_only=True, default=100)
    tol: float = setting("estimator.mhe.tolerance", "MHE (IPOPT) tolerance", minimum=0.0, open_minimum=True,
                         maximum=1.0, read_only=True, default=1e-10)

    def __post_init__(self) -> None:
        self.check_table()

    def disturbance_bound(self, params: TankParameters) -> float:
        """d_max [m^3/s]: the given one, else q_max."""
        return params.q_max if self.d_max == 0.0 else float(self.d_max)


def _transition(params: TankParameters) -> ca.Function:
    """F(z, u) = (euler_step(h, u, d), d)."""
    z, u = ca.SX.sym("z", 2), ca.SX.sym("u")
    return ca.Function("mhe_transition", [z, u], [ca.vertcat(euler_step(z[0], u, z[1], params), z[1])])


class MovingHorizonEstimator:
    """MHE on z = (h, d) (see the module docstring), with the interface of
    :class:`~tank_estimator.filters.OffsetFreeFilter`: :meth:`correct` with y(t), read
    :attr:`level`, :attr:`disturbance`, then :meth:`propagate` with the applied u(t).

    A second :meth:`correct` at the same sample replaces that sample's measurement.
    Counters: :attr:`solves`, :attr:`failures`; :attr:`last_status`,
    :attr:`last_solve_time` [s] of the last NLP.
    """

    design_model = "nonlinear"

    def __init__(self, params: TankParameters, tuning: EstimatorTuning,
                 settings: MHESettings | None = None) -> None:
        self.params = params
        self.settings = MHESettings() if settings is None else settings
        self.M = self.settings.window
        self.d_max = self.settings.disturbance_bound(params)
        self._F = _transition(params)
        self._arrival = ExtendedKalmanFilter(params, tuning)  # the prior of the window's first sample
        self._ekf = ExtendedKalmanFilter(params, tuning)  # all samples: the fallback
        self._build()
        self.solves = self.failures = 0
        self.reset()

    # -- tuning (the estimator node replaces it at run time) -------------------------------
    @property
    def tuning(self) -> EstimatorTuning:
        return self._ekf.tuning

    @tuning.setter
    def tuning(self, tuning: EstimatorTuning) -> None:
        self._arrival.tuning = self._ekf.tuning = tuning

    # -- the NLP, built once ---------------------------------------------------------------
    def _build(self) -> None:
        M, p = self.M, self.params
        y, wy = ca.SX.sym("y", M + 1), ca.SX.sym("wy", M + 1)
        u, active = ca.SX.sym("u", M), ca.SX.sym("active", M)
        zbar, P_inv, Qw_inv = ca.SX.sym("zbar", 2), ca.SX.sym("P_inv", 2, 2), ca.SX.sym("Qw_inv", 2)
        z = [ca.SX.sym(f"z_{i}", 2) for i in range(M + 1)]
        w = [ca.SX.sym(f"w_{i}", 2) for i in range(M)]
        e0 = z[0] - zbar
        cost = ca.mtimes([e0.T, P_inv, e0])
        g = []
        for i in range(M + 1):
            cost += wy[i] * (y[i] - z[i][0]) ** 2
        for i in range(M):
            cost += Qw_inv[0] * w[i][0] ** 2 + Qw_inv[1] * w[i][1] ** 2
            g.append(z[i + 1] - active[i] * self._F(z[i], u[i]) - (1 - active[i]) * z[i] - w[i])
        x = ca.vertcat(*[ca.vertcat(z[i], w[i]) for i in range(M)], z[M])
        params = ca.vertcat(y, wy, u, active, zbar, ca.reshape(P_inv, 4, 1), Qw_inv)
        nlp = {"x": x, "p": params, "f": cost, "g": ca.vertcat(*g) if g else ca.SX(0, 1)}
        options = {
            "print_time": False, "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "tol": self.settings.tol, "max_iter": self.settings.max_iter,
                      "bound_relax_factor": 0.0, "mu_strategy": "adaptive",
                      "warm_start_init_point": "yes", "warm_start_bound_push": 1e-9,
                      "warm_start_mult_bound_push": 1e-9, "warm_start_slack_bound_push": 1e-9},
        }
        self._solver = ca.nlpsol("mhe", "ipopt", nlp, options)
        self._n_x, self._n_g = x.shape[0], 2 * M
        inf = np.inf
        self._lbx_node = np.array([DESIGN_LEVEL_FLOOR, -self.d_max])
        self._ubx_node = np.array([p.h_max, self.d_max])
        self._lbg = np.zeros(self._n_g)
        self._ubg = np.zeros(self._n_g)
        self._inf = inf

    # -- state -------------------------------------------------------------------------------
    def reset(self, level: float | None = None, disturbance: float | None = None) -> None:
        """Forget the window; the prior is (``level``, ``disturbance``) with P_0, the level
        by default that of the first measurement (h_L until it arrives), the disturbance d_0."""
        if level is not None and not math.isfinite(level):
            raise ValueError(f"initial level must be finite, got {level}")
        if disturbance is not None and not math.isfinite(disturbance):
            raise ValueError(f"initial disturbance must be finite, got {disturbance}")
        self._given_level = level is not None
        self._arrival.reset(level=level, disturbance=disturbance)  # level None: started by the first measurement
        self._ekf.reset(level=level, disturbance=disturbance)
        self._y: list[float] = []  # measurement of each sample in the window (nan: none)
        self._u: list[float] = []  # input from each sample to the next
        self._warm: dict[str, np.ndarray] | None = None
        self._smoothed_prior: np.ndarray | None = None
        self.z = self._arrival.z.copy()
        self.innovation = 0.0
        self.last_status = ""
        self.last_solve_time = 0.0

    @property
    def level(self) -> float:
        """Estimated level h [m]."""
        return float(self.z[0])

    @property
    def disturbance(self) -> float:
        """Estimated inlet-flow disturbance d [m^3/s]."""
        return float(self.z[1])

    @property
    def window_length(self) -> int:
        """Samples in the window now (M + 1 once full)."""
        return len(self._y)

    # -- the two steps ---------------------------------------------------------------------
    def correct(self, y: float, applied_flow: float | None = None) -> None:
        """Add the measured level ``y`` [m] of this sample and re-estimate over the window.
        The first measurement starts the prior as the EKF starts (:meth:`OffsetFreeFilter.start`,
        with ``applied_flow``, the flow applied before it, if known)."""
        if not isinstance(y, (int, float, np.floating)) or not math.isfinite(y):
            raise ValueError(f"measured level must be finite, got {y}")
        y = float(y)
        if not self._y:  # the first sample of the window
            if not self._given_level and not self._arrival.started:  # start from the first measurement
                self._arrival.start(y, applied_flow)
            self._y.append(y)
        else:
            self._y[-1] = y
        self._ekf.correct(y, applied_flow)
        self.innovation = y - self.level
        self._estimate()

    def propagate(self, u: float) -> None:
        """Time update with the applied inlet flow ``u`` [m^3/s]: a new sample (without a
        measurement until :meth:`correct`), the estimate its prediction F(z_t, u)."""
        if not isinstance(u, (int, float, np.floating)) or not math.isfinite(u):
            raise ValueError(f"applied inlet flow must be finite, got {u}")
        u = float(u)
        self._ekf.propagate(u)
        if not self._y:  # no measurement yet: a given prior moves, else the start waits for y(0)
            if self._given_level:
                self._arrival.propagate(u)
                self.z = self._arrival.z.copy()
            return
        self._u.append(u)
        self._y.append(math.nan)
        self._smoothed_prior = None
        if len(self._y) > self.M + 1:  # the oldest sample leaves the window
            y_old, u_old = self._y.pop(0), self._u.pop(0)
            if math.isfinite(y_old):
                self._arrival.correct(y_old)
            self._arrival.propagate(u_old)
            if self._warm is not None:  # the last window's estimate of the new first sample
                self._smoothed_prior = self._warm["x"][STAGE:STAGE + 2].copy()
        if self._warm is not None:
            self._shift_warm_start(u)
        self.z = self._clip(np.asarray(self._F(self.z, u), dtype=float).ravel())

    # -- the solve ---------------------------------------------------------------------------
    def _clip(self, z: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(z, self._lbx_node), self._ubx_node)

    def _prior(self) -> tuple[np.ndarray, np.ndarray]:
        """zbar and P of the arrival cost."""
        P = self._arrival.P
        if self.settings.arrival == "smoothed" and self._smoothed_prior is not None:
            return self._clip(self._smoothed_prior), P
        return self._clip(self._arrival.z.copy()), P

    def _parameters(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The parameter vector, the bounds of the variables of this window."""
        M, n = self.M, len(self._y)
        pad = M + 1 - n
        y = np.zeros(M + 1)
        wy = np.zeros(M + 1)
        meas = np.asarray(self._y, dtype=float)
        has = np.isfinite(meas)
        y[pad:][has] = meas[has]
        wy[pad:][has] = 1.0 / self.tuning.R
        u = np.zeros(M)
        u[pad:] = self._u
        active = np.zeros(M)
        active[pad:] = 1.0
        zbar, P = self._prior()
        P_inv = np.linalg.inv(P + 1e-12 * np.eye(2))
        q = np.array([self.tuning.q_h, self.tuning.q_d])
        Qw_inv = np.where(q > 0.0, 1.0 / np.where(q > 0.0, q, 1.0), 0.0)
        p = np.concatenate((y, wy, u, active, zbar, P_inv.ravel(order="F"), Qw_inv))
        lbx = np.empty(self._n_x)
        ubx = np.empty(self._n_x)
        for i in range(M + 1):
            lbx[STAGE * i:STAGE * i + 2], ubx[STAGE * i:STAGE * i + 2] = self._lbx_node, self._ubx_node
        for i in range(M):
            free = active[i] > 0.0
            for j in range(2):
                bound = self._inf if (free and q[j] > 0.0) else 0.0
                lbx[STAGE * i + 2 + j], ubx[STAGE * i + 2 + j] = -bound, bound
        return p, lbx, ubx

    def _cold_start(self, u: np.ndarray, active: np.ndarray, zbar: np.ndarray) -> np.ndarray:
        """The model rolled out from the prior through the window, w = 0."""
        x = np.zeros(self._n_x)
        z = zbar.copy()
        for i in range(self.M):
            x[STAGE * i:STAGE * i + 2] = z
            if active[i] > 0.0:
                z = self._clip(np.asarray(self._F(z, u[i]), dtype=float).ravel())
        x[STAGE * self.M:] = z
        return x

    def _shift_warm_start(self, u: float) -> None:
        """Shift the last solution one sample earlier; the new sample is the prediction."""
        w = self._warm
        x = np.concatenate((w["x"][STAGE:], np.zeros(STAGE)))
        last = self._clip(np.asarray(self._F(x[-STAGE - 2:-STAGE], u), dtype=float).ravel())
        x[-STAGE:-2] = 0.0
        x[-2:] = last
        lam_x = np.concatenate((w["lam_x"][STAGE:], np.zeros(STAGE)))
        lam_g = np.concatenate((w["lam_g"][ROWS:], np.zeros(ROWS)))
        self._warm = {"x": x, "lam_x": lam_x, "lam_g": lam_g}

    def _estimate(self) -> None:
        p, lbx, ubx = self._parameters()
        M = self.M
        if self._warm is None:
            args = {"x0": self._cold_start(p[2 * M + 2:3 * M + 2], p[3 * M + 2:4 * M + 2],
                                           p[4 * M + 2:4 * M + 4])}
        else:
            args = {"x0": np.clip(self._warm["x"], lbx, ubx), "lam_x0": self._warm["lam_x"],
                    "lam_g0": self._warm["lam_g"]}
        start = time.perf_counter()
        try:
            sol = self._solver(p=p, lbx=lbx, ubx=ubx, lbg=self._lbg, ubg=self._ubg, **args)
            error = ""
        except RuntimeError as exc:  # an evaluation error inside CasADi
            sol, error = None, f"exception: {exc}"
        self.last_solve_time = time.perf_counter() - start
        self.solves += 1
        try:
            stats = self._solver.stats()
        except RuntimeError:
            stats = {}
        self.last_status = str(stats.get("return_status", error or "no status"))
        x = None if sol is None else np.asarray(sol["x"], dtype=float).ravel()
        if x is None or not stats.get("success", False) or not np.all(np.isfinite(x)):
            self.failures += 1
            self._warm = None
            self._smoothed_prior = None
            self.z = self._clip(self._ekf.z.copy())
            return
        self._warm = {"x": x, "lam_x": np.asarray(sol["lam_x"], dtype=float).ravel(),
                      "lam_g": np.asarray(sol["lam_g"], dtype=float).ravel()}
        self.z = self._clip(x[STAGE * M:STAGE * M + 2])
