"""Building the estimators: one filter per design model (:mod:`tank_plant.modes`), the
nonlinear one by ``estimator.method``: ``ekf`` (extended Kalman filter) or ``mhe``
(moving-horizon estimator, SPEC section 7); the linear one is always the Kalman filter."""
from __future__ import annotations

from tank_estimator.filters import EstimatorTuning, LinearKalmanFilter, make_filter
from tank_estimator.mhe import MHESettings, MovingHorizonEstimator
from tank_plant.model import TankParameters

#: The values of ``estimator.method`` (``--estimator``).
ESTIMATOR_METHODS = ("ekf", "mhe")


def make_estimators(params: TankParameters, tuning: EstimatorTuning, method: str = "ekf",
                    mhe: MHESettings | None = None) -> dict:
    """design model -> its estimator; ValueError naming the methods for an unknown one."""
    if method not in ESTIMATOR_METHODS:
        raise ValueError(f"estimator.method must be one of {', '.join(ESTIMATOR_METHODS)}, got {method!r}")
    nonlinear = make_filter("nonlinear", params, tuning) if method == "ekf" else \
        MovingHorizonEstimator(params, tuning, MHESettings() if mhe is None else mhe)
    return {"nonlinear": nonlinear, "linear": LinearKalmanFilter(params, tuning)}
