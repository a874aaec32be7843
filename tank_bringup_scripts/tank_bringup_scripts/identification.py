"""Identification of the tank's parameters from a recorded experiment (CasADi + IPOPT, no ROS).

Output-error least squares through the one model, :func:`tank_plant.model.level_rate`: the
levels h_k are simulated from h_0 with the recorded flows u_k (applied on [t_k, t_{k+1})) plus a
constant unknown inflow disturbance d, and the parameters to fit (some of k_v, R2, R1), d and
h_0 minimise sum_k (y_k - h_k)^2 over the measured levels y_k. The simulation is a classical
Runge-Kutta integration of level_rate, :data:`SUBSTEPS` steps a sample, written as multiple
shooting (every h_k a variable, h_{k+1} = F(h_k, u_k + d) a constraint), which IPOPT solves in
a few iterations from the design model's values.

The 95 % confidence intervals are those of the linearised problem: cov = s^2 (J^T J)^-1 with
J the sensitivities of the simulated levels to (parameters, d, h_0) at the estimate and
s^2 = RSS/(N - n), half-widths t_{0.975, N-n}*sqrt(cov_ii). A parameter the data does not
excite has a wide (or no) interval: :func:`identify` refuses it, by name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from tank_plant.model import DESIGN_LEVEL_FLOOR, TankParameters, level_rate

#: Fittable parameters: the name of their setting (tank.<name>) -> the field of TankParameters.
FITTABLE = {"valve_coefficient": "k_v", "radius_bottom": "R2", "radius_top": "R1"}
DEFAULT_FIT = ("valve_coefficient", "radius_bottom")
#: Runge-Kutta steps per sample.
SUBSTEPS = 4
#: A parameter whose 95 % half-width exceeds this fraction of its value is not excited.
MAX_RELATIVE_INTERVAL = 0.05
#: Flow scale of the disturbance variable [m^3/s].
FLOW_SCALE = 1e-3


class NotExcited(ValueError):
    """The data does not determine the named parameters."""


@dataclass(frozen=True)
class Record:
    """Samples of an experiment: t_k [s] (uniform, T_s apart), measured levels y_k [m], the
    flows u_k [m^3/s] applied on [t_k, t_k + T_s)."""

    t: np.ndarray
    level: np.ndarray
    flow: np.ndarray

    def __post_init__(self) -> None:
        t, y, u = (np.asarray(a, dtype=float) for a in (self.t, self.level, self.flow))
        if not (t.shape == y.shape == u.shape and t.ndim == 1):
            raise ValueError(f"record: t, level and flow must be 1-D of one length, got {t.shape}, {y.shape}, {u.shape}")
        if t.size < 10:
            raise ValueError(f"record: at least 10 samples are needed, got {t.size}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
            raise ValueError("record: non-finite values")
        steps = np.diff(t)
        T_s = float(np.median(steps))
        bad = np.flatnonzero(np.abs(steps - T_s) > 1e-3 * T_s)
        if T_s <= 0.0 or bad.size:
            where = f"between t = {t[bad[0]]} and {t[bad[0] + 1]} s" if bad.size else ""
            raise ValueError(f"record: samples must be uniform in time (T_s = {T_s} s); a gap {where}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "level", y)
        object.__setattr__(self, "flow", u)

    @property
    def sample_time(self) -> float:
        return float(self.t[1] - self.t[0])

    def split(self, holdout: float) -> tuple["Record", "Record"]:
        """The first (1 - holdout) of the samples to fit, the rest to validate."""
        n = int(round(len(self.t) * (1.0 - holdout)))
        if min(n, len(self.t) - n) < 10:
            raise ValueError(f"holdout {holdout} of {len(self.t)} samples leaves {n} to fit and {len(self.t) - n} to "
                             "validate: 10 each at least")
        return Record(self.t[:n], self.level[:n], self.flow[:n]), Record(self.t[n:], self.level[n:], self.flow[n:])


@dataclass(frozen=True)
class Estimate:
    name: str  # tank.<name>, or "disturbance" [m^3/s]
    value: float
    half_width: float  # of the 95 % confidence interval

    @property
    def interval(self) -> tuple[float, float]:
        return self.value - self.half_width, self.value + self.half_width


@dataclass(frozen=True)
class Identification:
    params: TankParameters  # the design tank with the fitted parameters
    estimates: tuple[Estimate, ...]  # the fitted parameters, then the disturbance
    initial_levels: tuple[float, ...]  # h_0 of each fitted record [m]
    residual_rms: float  # on the fitted samples [m]
    validation_rms: float  # on the held-out samples [m]; nan without
    segments: tuple[Record, ...]  # the fitted records
    validation: Record | None
    fitted: tuple[np.ndarray, ...]  # the model's levels on each fitted record
    predicted: np.ndarray | None  # and on the validation record

    def estimate(self, name: str) -> Estimate:
        return next(e for e in self.estimates if e.name == name)


class _Tank:
    """The attributes of TankParameters that level_rate reads, some of them CasADi symbols."""

    def __init__(self, base: TankParameters, values: dict[str, object]) -> None:
        for field_name in ("k_v", "R1", "R2", "h_max"):
            setattr(self, field_name, values.get(field_name, getattr(base, field_name)))


def _step_function(base: TankParameters, fit: tuple[str, ...], T_s: float) -> ca.Function:
    """F(h, q, theta) -> the level after T_s at the inflow q, theta the fitted fields."""
    h, q = ca.SX.sym("h"), ca.SX.sym("q")
    theta = ca.SX.sym("theta", len(fit))
    tank = _Tank(base, {FITTABLE[name]: theta[i] for i, name in enumerate(fit)})
    dt = T_s / SUBSTEPS
    x = h
    for _ in range(SUBSTEPS):
        k1 = level_rate(x, q, tank, DESIGN_LEVEL_FLOOR)
        k2 = level_rate(x + 0.5 * dt * k1, q, tank, DESIGN_LEVEL_FLOOR)
        k3 = level_rate(x + 0.5 * dt * k2, q, tank, DESIGN_LEVEL_FLOOR)
        k4 = level_rate(x + dt * k3, q, tank, DESIGN_LEVEL_FLOOR)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [h, q, theta], [x])


def _simulate(step: ca.Function, h0: float, flows: np.ndarray, d: float, theta: np.ndarray) -> np.ndarray:
    out = np.empty(len(flows))
    h = h0
    for k, u in enumerate(flows):
        out[k] = h
        h = float(step(h, u + d, theta))
    return out


def identify(records: list[Record], base: TankParameters, fit: tuple[str, ...] = DEFAULT_FIT, holdout: float = 0.25,
             max_relative_interval: float = MAX_RELATIVE_INTERVAL) -> Identification:
    """Fit ``fit`` (names of :data:`FITTABLE`) and the inflow disturbance to ``records`` (each its
    own experiment, its own initial level). Validation: with several records the last one, with
    one its last ``holdout``. Raises :class:`NotExcited` naming every parameter whose 95 %
    interval is wider than ``max_relative_interval`` of its value."""
    unknown = [name for name in fit if name not in FITTABLE]
    if unknown or not fit or len(set(fit)) != len(fit):
        raise ValueError(f"--fit: names among {list(FITTABLE)}, each once, got {list(fit)}")
    if not 0.0 <= holdout < 0.9:
        raise ValueError(f"holdout must lie in [0, 0.9), got {holdout}")
    if not records:
        raise ValueError("no record to identify from")
    T_s = records[0].sample_time
    if any(abs(r.sample_time - T_s) > 1e-6 * T_s for r in records):
        raise ValueError(f"the records' sample times differ: {[r.sample_time for r in records]}")
    if len(records) > 1:
        segments, validation = list(records[:-1]), records[-1]
    elif holdout > 0.0:
        first, validation = records[0].split(holdout)
        segments = [first]
    else:
        segments, validation = [records[0]], None
    step = _step_function(base, fit, T_s)
    nominal = np.array([getattr(base, FITTABLE[name]) for name in fit])
    m = len(fit)

    # multiple shooting: scaled parameters p (theta = p*nominal), scaled disturbance, the levels
    p = ca.MX.sym("p", m)
    d = ca.MX.sym("d")
    theta = p * nominal
    levels, constraints, cost = [], [], 0
    for i, seg in enumerate(segments):
        n = len(seg.level)
        h = ca.MX.sym(f"h{i}", n)
        nexts = step.map(n - 1)(h[:-1].T, ca.DM(seg.flow[:-1]).T + d * FLOW_SCALE, ca.repmat(theta, 1, n - 1))
        constraints.append(h[1:] - nexts.T)
        cost += ca.sumsqr(ca.DM(seg.level) - h)
        levels.append(h)
    solver = ca.nlpsol("identify", "ipopt", {"x": ca.vertcat(p, d, *levels), "f": cost, "g": ca.vertcat(*constraints)},
                       {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-12,
                        "ipopt.acceptable_tol": 1e-10, "ipopt.max_iter": 500})
    y_all = np.concatenate([seg.level for seg in segments])
    w0 = np.concatenate([np.ones(m), [0.0], np.clip(y_all, 0.0, base.h_max)])
    lbw = np.concatenate([0.2 * np.ones(m), [-base.q_max / FLOW_SCALE], np.zeros(y_all.size)])
    ubw = np.concatenate([5.0 * np.ones(m), [base.q_max / FLOW_SCALE], base.h_max * np.ones(y_all.size)])
    solution = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
    if not solver.stats()["success"]:
        raise NotExcited(f"the fit did not converge ({solver.stats()['return_status']}): the data may not "
                         f"excite {', '.join(fit)}")
    x = np.asarray(solution["x"]).ravel()
    theta_hat, d_hat = x[:m] * nominal, x[m] * FLOW_SCALE
    starts = np.cumsum([0] + [len(seg.level) for seg in segments])[:-1] + m + 1
    h0_hat = [float(x[j]) for j in starts]

    # sensitivities of the single-shooting simulation to (theta, d, each segment's h0) at the estimate
    z = ca.MX.sym("z", m + 1 + len(segments))
    simulated = []
    for i, seg in enumerate(segments):
        sim = [z[m + 1 + i]]
        for k in range(len(seg.level) - 1):
            sim.append(step(sim[-1], seg.flow[k] + z[m], z[:m]))
        simulated += sim
    jacobian = ca.Function("J", [z], [ca.jacobian(ca.vertcat(*simulated), z)])
    J = np.asarray(jacobian(np.concatenate([theta_hat, [d_hat], h0_hat])))
    fitted = [_simulate(step, h0, seg.flow, d_hat, theta_hat) for h0, seg in zip(h0_hat, segments)]
    residuals = y_all - np.concatenate(fitted)
    dof = residuals.size - J.shape[1]
    s2 = float(residuals @ residuals) / dof
    from scipy.stats import t as student_t

    quantile = float(student_t.ppf(0.975, dof))
    try:
        half = quantile * np.sqrt(np.clip(np.diag(s2 * np.linalg.inv(J.T @ J)), 0.0, None))
    except np.linalg.LinAlgError:
        half = np.full(J.shape[1], math.inf)
    weak = [i for i in range(m) if not half[i] <= max_relative_interval * abs(theta_hat[i])]
    if weak:
        raise NotExcited("the data does not excite " + ", ".join(
            f"{fit[i]} (95 % interval ±{half[i] / abs(theta_hat[i]):.1%} of its value)" for i in weak)
            + ": record an experiment whose level and flow vary more "
            "(python -m tank_bringup_scripts.run --scenario identification)")
    params = replace(base, **{FITTABLE[name]: float(theta_hat[i]) for i, name in enumerate(fit)})
    estimates = tuple(Estimate(name, float(theta_hat[i]), float(half[i])) for i, name in enumerate(fit)) + (
        Estimate("disturbance", float(d_hat), float(half[m])),)
    if validation is None:
        predicted, validation_rms = None, math.nan
    else:  # from the fit's last state on (one record) or from the validation's first measured level
        if len(records) == 1:
            h_start = float(step(fitted[-1][-1], segments[-1].flow[-1] + d_hat, theta_hat))
        else:
            h_start = float(validation.level[0])
        predicted = _simulate(step, h_start, validation.flow, d_hat, theta_hat)
        validation_rms = float(np.sqrt(np.mean((validation.level - predicted) ** 2)))
    return Identification(params, estimates, tuple(h0_hat), float(np.sqrt(np.mean(residuals ** 2))), validation_rms,
                          tuple(segments), validation, tuple(fitted), predicted)
