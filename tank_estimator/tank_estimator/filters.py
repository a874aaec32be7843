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
:attr:`disturbance`; :meth:`propagate` with the applied u(t).
"""
from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from tank_plant.model import LinearModel, TankParameters, euler_step, linearise
from tank_plant.params import load_config, require

TUNING_NAMES = {
    "q_h": "estimator.process_noise_level",
    "q_d": "estimator.process_noise_disturbance",
    "R": "estimator.measurement_noise",
    "p0_h": "estimator.initial_covariance_level",
    "p0_d": "estimator.initial_covariance_disturbance",
    "d0": "estimator.initial_disturbance",
}

H = np.array([[1.0, 0.0]])


@dataclass(frozen=True)
class EstimatorTuning:
    """Covariances of the offset-free filters (SPEC section 4 defaults in estimator.yaml).

    ``q_h`` [m^2] and ``q_d`` [(m^3/s)^2] process noise; ``R`` [m^2] measurement
    noise; ``p0_h``, ``p0_d`` initial covariance; ``d0`` initial disturbance [m^3/s].
    """

    q_h: float
    q_d: float
    R: float
    p0_h: float
    p0_d: float
    d0: float = 0.0

    def __post_init__(self) -> None:
        for field, name in TUNING_NAMES.items():
            value = getattr(self, field)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for field in ("q_h", "q_d", "p0_h", "p0_d"):
            if getattr(self, field) < 0.0:
                raise ValueError(f"{TUNING_NAMES[field]} must be >= 0, got {getattr(self, field)}")
        if self.R <= 0.0:
            raise ValueError(f"{TUNING_NAMES['R']} must be > 0, got {self.R}")

    @property
    def Q_w(self) -> np.ndarray:
        return np.diag([self.q_h, self.q_d])

    @property
    def P_0(self) -> np.ndarray:
        return np.diag([self.p0_h, self.p0_d])

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> "EstimatorTuning":
        return cls(**{field: require(values, name, float, source) for field, name in TUNING_NAMES.items()})

    def to_mapping(self) -> dict[str, float]:
        return {name: getattr(self, field) for field, name in TUNING_NAMES.items()}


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
        """Back to the initial state (level h_L unless given) and covariance P_0."""
        level = self.params.h_L if level is None else level
        disturbance = self.tuning.d0 if disturbance is None else disturbance
        self.z = np.array([self._to_state(level), disturbance], dtype=float)
        self.P = self.tuning.P_0.copy()
        self.innovation = 0.0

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
    def correct(self, y: float) -> None:
        """Measurement update with the measured level ``y`` [m] (Joseph form)."""
        if not math.isfinite(y):
            raise ValueError(f"measured level must be finite, got {y}")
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
