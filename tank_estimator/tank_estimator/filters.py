r"""Offset-free estimators: a Kalman filter per design model on the augmented state.

Disturbance model: an unmeasured inlet-flow disturbance ``d`` [m^3/s], constant
over time (random walk), added to the input; measured output ``y = h + v``::

    z = (x, d),   z+ = F(z, u) + w,   y = H z + v,   H = [1, 0]
    w ~ N(0, Q_w),  Q_w = diag(q_h, q_d),   v ~ N(0, R)

* :class:`ExtendedKalmanFilter`: nonlinear design model (NMPC), x = h, the
  Euler model of :func:`tank_plant.model.euler_step`; its Jacobian is taken by
  automatic differentiation of that same function.
* :class:`LinearKalmanFilter`: linear design model (LMPC), x = dh = h - h_L,
  ``dx+ = a_d dx + b_d (du + d)``, from :func:`tank_plant.model.linearise`.

Use at each sample t: :meth:`correct` with y(t); read :attr:`level`,
:attr:`disturbance`; :meth:`propagate` with the applied u(t). The first
measurement starts the filter (:meth:`start`): level y(0), and the disturbance
that makes y(0) a steady state of the design model under the flow applied before
it (0 for the EKF on a tank at rest, so a start at any steady state is bumpless).
"""
from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass


import casadi as ca
import numpy as np

from tank_plant.model import DESIGN_LEVEL_FLOOR, LinearModel, TankParameters, euler_step, linearise, outflow
from tank_plant.params import load_config
from tank_plant.table import SettingsTable, setting

H = np.array([[1.0, 0.0]])


@dataclass(frozen=True)
class EstimatorTuning(SettingsTable):
    """Covariances of the offset-free filters (SPEC section 4 defaults in estimator.yaml):
    Q_w = diag(q_h, q_d) process noise, R measurement noise, P_0 = diag(p0_h, p0_d), d_0."""

    q_h: float = setting("estimator.process_noise_level", "process noise of the level Q_w[0,0]", "m^2",
                         minimum=0.0)
    q_d: float = setting("estimator.process_noise_disturbance", "process noise of the disturbance Q_w[1,1]",
                         "(m^3/s)^2", minimum=0.0)
    R: float = setting("estimator.measurement_noise", "measurement noise variance R", "m^2", minimum=0.0,
                       open_minimum=True)
    p0_h: float = setting("estimator.initial_covariance_level", "initial covariance of the level P_0[0,0]", "m^2",
                          minimum=0.0, read_only=True)
    p0_d: float = setting("estimator.initial_covariance_disturbance",
                          "initial covariance of the disturbance P_0[1,1]", "(m^3/s)^2", minimum=0.0, read_only=True)
    d0: float = setting("estimator.initial_disturbance",
                        "initial disturbance estimate d_0 when the flow before the first measurement is unknown",
                        "m^3/s", minimum=-1.0, maximum=1.0, read_only=True, default=0.0)

    def __post_init__(self) -> None:
        self.check_table()

    @property
    def Q_w(self) -> np.ndarray:
        return np.diag([self.q_h, self.q_d])

    @property
    def P_0(self) -> np.ndarray:
        return np.diag([self.p0_h, self.p0_d])


def load_estimator_tuning(*paths: str | os.PathLike[str]) -> EstimatorTuning:
    return load_config(EstimatorTuning.from_mapping, "tank_estimator", "estimator.yaml", paths)


class OffsetFreeFilter(ABC):
    """Kalman filter on z = (x, d); subclasses define the transition F(z, u) and its Jacobian."""

    #: which design model the filter belongs to: "nonlinear" or "linear"
    design_model = ""

    def __init__(self, params: TankParameters, tuning: EstimatorTuning) -> None:
        self.params = params
        self.tuning = tuning
        self.reset()

    def reset(self, level: float | None = None, disturbance: float | None = None) -> None:
        """Forget everything: the next :meth:`correct` starts the filter from its
        measurement. With ``level`` the filter starts at once at (level, disturbance or
        d_0), covariance P_0."""
        self.started = False
        self.innovation = 0.0
        self.P = self.tuning.P_0.copy()
        self.z = np.array([self._to_state(self.params.h_L), self.tuning.d0], dtype=float)
        if level is not None:
            self.start(level, disturbance=disturbance)

    def start(self, y: float, applied_flow: float | None = None, disturbance: float | None = None) -> None:
        """Initial state from the first measurement ``y`` [m] (SPEC section 4), P = P_0.

        The disturbance starts at ``disturbance`` if given; else, when the flow applied
        before the measurement ``applied_flow`` [m^3/s] is known, at the one that makes
        (y, applied_flow) a steady state of the design model,
        d_0 = q_ss(y) - applied_flow (:meth:`steady_state_inflow`), so that a start at a
        steady state is bumpless for either design model; else at the tuning's d_0."""
        if not math.isfinite(y):
            raise ValueError(f"measured level must be finite, got {y}")
        level = min(max(float(y), 0.0), self.params.h_max)
        if disturbance is None:
            disturbance = self.tuning.d0 if applied_flow is None else self.steady_state_inflow(level) - applied_flow
        self.z = np.array([self._to_state(level), float(disturbance)], dtype=float)
        self.P = self.tuning.P_0.copy()
        self.innovation = 0.0
        self.started = True

    # -- what the controller uses ---------------------------------------------------
    @property
    def level(self) -> float:
        """Estimated level h [m]."""
        return self._to_level(self.z[0])

    @property
    def disturbance(self) -> float:
        """Estimated inlet-flow disturbance d [m^3/s]."""
        return float(self.z[1])

    # -- the two steps ---------------------------------------------------------------
    def correct(self, y: float, applied_flow: float | None = None) -> None:
        """Measurement update with the measured level ``y`` [m] (Joseph form). The first
        measurement starts the filter instead (:meth:`start`, with ``applied_flow``, the
        flow applied over the sample before it, if known)."""
        if not math.isfinite(y):
            raise ValueError(f"measured level must be finite, got {y}")
        if not self.started:
            self.start(y, applied_flow)
            return
        S = float((H @ self.P @ H.T)[0, 0]) + self.tuning.R
        K = (self.P @ H.T) / S
        self.innovation = float(y - self.level)
        self.z = self.z + K[:, 0] * self.innovation
        I_KH = np.eye(2) - K @ H
        self.P = I_KH @ self.P @ I_KH.T + self.tuning.R * (K @ K.T)
        self._clip()

    def propagate(self, u: float) -> None:
        """Time update over one sample with the applied inlet flow ``u`` [m^3/s]."""
        if not math.isfinite(u):
            raise ValueError(f"applied inlet flow must be finite, got {u}")
        if not self.started:
            return  # nothing to propagate before the first measurement
        F = self._jacobian(self.z, u)
        self.z = self._transition(self.z, u)
        self.P = F @ self.P @ F.T + self.tuning.Q_w
        self._clip()

    def _clip(self) -> None:
        # The level cannot leave the tank; keeping the estimate there keeps the design
        # model's linearisation where it is valid.
        lo, hi = self._to_state(0.0), self._to_state(self.params.h_max)
        self.z[0] = min(max(self.z[0], lo), hi)
        self.P = 0.5 * (self.P + self.P.T)

    # -- model-specific ---------------------------------------------------------------
    @abstractmethod
    def steady_state_inflow(self, level: float) -> float:
        """Total inflow u + d [m^3/s] that holds ``level`` [m] in the design model."""

    @abstractmethod
    def _to_state(self, level: float) -> float:
        ...

    @abstractmethod
    def _to_level(self, x: float) -> float:
        ...

    @abstractmethod
    def _transition(self, z: np.ndarray, u: float) -> np.ndarray:
        ...

    @abstractmethod
    def _jacobian(self, z: np.ndarray, u: float) -> np.ndarray:
        ...


class ExtendedKalmanFilter(OffsetFreeFilter):
    """EKF on (h, d) for the nonlinear (Euler) design model of the NMPC."""

    design_model = "nonlinear"

    def __init__(self, params: TankParameters, tuning: EstimatorTuning) -> None:
        z, u = ca.SX.sym("z", 2), ca.SX.sym("u")
        z_next = ca.vertcat(euler_step(z[0], u, z[1], params), z[1])
        self._f = ca.Function("ekf_transition", [z, u], [z_next, ca.jacobian(z_next, z)])
        super().__init__(params, tuning)

    def steady_state_inflow(self, level: float) -> float:
        """x = x + T_s (q - k_v sqrt(x)) / A(x)  =>  q = k_v sqrt(max(x, floor))."""
        return float(outflow(level, self.params, DESIGN_LEVEL_FLOOR))

    def _to_state(self, level: float) -> float:
        return float(level)

    def _to_level(self, x: float) -> float:
        return float(x)

    def _transition(self, z: np.ndarray, u: float) -> np.ndarray:
        return np.asarray(self._f(z, u)[0], dtype=float).ravel()

    def _jacobian(self, z: np.ndarray, u: float) -> np.ndarray:
        return np.asarray(self._f(z, u)[1], dtype=float)


class LinearKalmanFilter(OffsetFreeFilter):
    """Kalman filter on (dh, d) for the linear design model of the LMPC."""

    design_model = "linear"

    def __init__(self, params: TankParameters, tuning: EstimatorTuning, model: LinearModel | None = None) -> None:
        self.model = linearise(params) if model is None else model
        self.F = np.array([[self.model.a_d, self.model.b_d], [0.0, 1.0]])
        super().__init__(params, tuning)

    def steady_state_inflow(self, level: float) -> float:
        """dx = a_d dx + b_d (du + d)  =>  q = q_L + (1 - a_d) dx / b_d."""
        m = self.model
        return m.q_L + (1.0 - m.a_d) * (level - m.h_L) / m.b_d

    def _to_state(self, level: float) -> float:
        return float(level) - self.model.h_L

    def _to_level(self, x: float) -> float:
        return float(x) + self.model.h_L

    def _transition(self, z: np.ndarray, u: float) -> np.ndarray:
        return np.array([self.model.step(z[0], u - self.model.q_L, z[1]), z[1]])

    def _jacobian(self, z: np.ndarray, u: float) -> np.ndarray:
        return self.F


def make_filter(design_model: str, params: TankParameters, tuning: EstimatorTuning) -> OffsetFreeFilter:
    """The filter of a design model: "nonlinear" (EKF) or "linear" (KF)."""
    if design_model == "nonlinear":
        return ExtendedKalmanFilter(params, tuning)
    if design_model == "linear":
        return LinearKalmanFilter(params, tuning)
    raise ValueError(f"design model must be 'nonlinear' or 'linear', got {design_model!r}")
