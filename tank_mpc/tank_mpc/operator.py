"""The operator's actions at given times (no rclpy): mode changes and manual flows.

A scenario schedules them (``scenario.operator.*``); the controller's supervisor applies
each at the first sample at or after its time, as it takes a trajectory point, so that the
offline loop and the ROS graph in lockstep apply it at the same sample. An action sets
``mode`` (one of :data:`tank_plant.modes.CONTROLLER_MODES`) and, in manual, the operator's
flow ``manual_flow`` [m^3/s] (ignored in an automatic mode).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from tank_plant.modes import CONTROLLER_MODES, MANUAL

#: An action at t is due at a sample at t - TIME_TOLERANCE or later [s] (a sim-time sample
#: is an integer number of nanoseconds, k*T_s rounded).
TIME_TOLERANCE = 1e-6


@dataclass(frozen=True)
class OperatorAction:
    t: float
    mode: str
    manual_flow: float = math.nan

    def __post_init__(self) -> None:
        if not math.isfinite(self.t) or self.t < 0.0:
            raise ValueError(f"operator action time must be finite and >= 0, got {self.t}")
        if self.mode not in CONTROLLER_MODES:
            raise ValueError(f"operator action mode must be one of {', '.join(CONTROLLER_MODES)}, got {self.mode!r}")
        if self.mode == MANUAL and not math.isfinite(self.manual_flow):
            raise ValueError(f"operator action at {self.t} s: manual needs a finite manual_flow, got {self.manual_flow}")


def operator_schedule(times: list[float], modes: list[str], manual_flows: list[float]) -> tuple[OperatorAction, ...]:
    """The actions of three parallel lists, in time order; ValueError if they do not fit."""
    if not len(times) == len(modes) == len(manual_flows):
        raise ValueError(f"operator schedule: times, modes and manual_flows must have the same length, "
                         f"got {len(times)}, {len(modes)}, {len(manual_flows)}")
    actions = tuple(OperatorAction(float(t), str(m), float(q)) for t, m, q in zip(times, modes, manual_flows))
    if any(b.t < a.t for a, b in zip(actions, actions[1:])):
        raise ValueError(f"operator schedule: times must not decrease, got {list(times)}")
    return actions
