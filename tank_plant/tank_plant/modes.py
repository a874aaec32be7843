"""The controller modes and the design model each one predicts with (no rclpy).

The one table the controller, the estimator and the scripts share: a mode's name is
what ``mode`` (controller parameter, ``--mode``) takes and what ``controller_mode``
carries; its design model says which offset-free filter feeds it (SPEC sections 2, 4, 7):

* ``nonlinear``: the Euler model x+ = x + T_s*(u + d - k_v*sqrt(x))/A(x), state h;
* ``linear``: the ZOH linearisation at (h_L, q_L), state dh = h - h_L.

Besides the automatic modes the controller has ``manual`` (the operator's flow, no solve):
it has no design model of its own; the estimator keeps the filter of the mode before it.
"""
from __future__ import annotations

#: Design models, each with its filter's fields in ``state_estimate``.
DESIGN_MODELS = ("nonlinear", "linear")

#: Controller mode -> design model.
MODE_DESIGN_MODEL = {
    "nmpc": "nonlinear",  # nonlinear MPC on the Euler model (CasADi)
    "lmpc": "linear",  # linear MPC on the linearisation at h_L (OSQP)
    "ltv": "nonlinear",  # successive linearisation of the Euler model along the last plan (OSQP), SPEC 7
}
MODES = tuple(MODE_DESIGN_MODEL)
#: The operator's mode: the flow ``manual_flow``, no controller solves.
MANUAL = "manual"
#: What the controller's ``mode`` and ``controller_mode`` take: the automatic modes and manual.
CONTROLLER_MODES = (*MODES, MANUAL)


def design_model(mode: str) -> str:
    """The design model of controller ``mode``; ValueError naming the modes otherwise."""
    try:
        return MODE_DESIGN_MODEL[mode]
    except KeyError:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}") from None
