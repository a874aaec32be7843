"""What the OPC UA bridge decides about the PLC's tags, without rclpy or asyncua.

* :class:`Scaling`: engineering value = raw*scale + offset (a PLC reports e.g. a level in
  mm or a flow in l/min; the stack works in m and m^3/s), and back for a write;
* :func:`check_reading`: whether a read value may be published (status good, finite, fresh,
  within the tag's range) and if not, why, by a short reason the bridge counts;
* :class:`Backoff`: the delay before the next connection attempt (doubles up to a maximum,
  back to the initial delay after a success);
* :data:`STAND_IN_TAGS`: the node ids (string ids in :data:`NAMESPACE_URI`) of the PLC
  stand-in, the bridge's defaults.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

#: Namespace of the PLC stand-in's tags.
NAMESPACE_URI = "urn:tank-mpc:plc"
#: The stand-in's tags by role (string node ids in NAMESPACE_URI).
STAND_IN_TAGS = {
    "level": "Tank.Level",                   # Double [m], read-only
    "flow_setpoint": "Tank.InletFlowSetpoint",  # Double [m^3/s], written by the bridge
    "applied_flow": "Tank.AppliedInletFlow",  # Double [m^3/s], the valve's flow now, read-only
    "heartbeat": "Tank.Heartbeat",            # UInt32, written by the bridge every sample
    "failsafe": "Tank.FailsafeActive",        # Boolean, read-only
    "local_mode": "Simulation.LocalMode",      # Boolean: True -> the setpoint is not writable
    "level_fault": "Simulation.LevelFault",    # String, one of LEVEL_FAULTS
}
#: The stand-in's level faults: none, a bad status, NaN, a value out of range, a level no
#: longer updated (its source timestamp ages, as when a PLC's scan stops).
LEVEL_FAULTS = ("", "BadSensorFailure", "nan", "out_of_range", "frozen")

#: Reasons a reading is not published (the counters of the bridge's diagnostics).
BAD_STATUS, NOT_FINITE, OUT_OF_RANGE, STALE = "bad_status", "not_finite", "out_of_range", "stale"
REJECTIONS = (BAD_STATUS, NOT_FINITE, OUT_OF_RANGE, STALE)


@dataclass(frozen=True)
class Scaling:
    """engineering = raw*scale + offset; ``scale`` finite and non-zero."""

    scale: float = 1.0
    offset: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.scale) and self.scale != 0.0 and math.isfinite(self.offset)):
            raise ValueError(f"tag scaling needs a finite non-zero scale and a finite offset, "
                             f"got scale={self.scale}, offset={self.offset}")

    def to_engineering(self, raw: float) -> float:
        return raw * self.scale + self.offset

    def to_raw(self, value: float) -> float:
        return (value - self.offset) / self.scale


@dataclass(frozen=True)
class Reading:
    """A value read from the PLC: raw value, whether its status code is good (and its name),
    its age [s] at the sample (None: no source timestamp)."""

    raw: object
    good: bool
    status: str = "Good"
    age: float | None = None


def check_reading(reading: Reading, scaling: Scaling, low: float, high: float,
                  max_age: float = 0.0) -> tuple[float | None, str | None]:
    """(the engineering value, None) if it may be published, else (None, the reason): a bad or
    uncertain status, a value that is no finite number, out of [low, high], or older than
    ``max_age`` seconds (0: not checked)."""
    if not reading.good:
        return None, BAD_STATUS
    try:
        raw = float(reading.raw)
    except (TypeError, ValueError):
        return None, NOT_FINITE
    value = scaling.to_engineering(raw)
    if not math.isfinite(value):
        return None, NOT_FINITE
    if not low <= value <= high:
        return None, OUT_OF_RANGE
    if max_age > 0.0 and reading.age is not None and reading.age > max_age:
        return None, STALE
    return value, None


@dataclass
class Backoff:
    """Delays between connection attempts: ``initial``, then times ``factor`` each failure, at
    most ``maximum`` [s]; :meth:`reset` after a successful connection."""

    initial: float = 0.5
    factor: float = 2.0
    maximum: float = 8.0

    def __post_init__(self) -> None:
        if not (0.0 < self.initial <= self.maximum and self.factor >= 1.0):
            raise ValueError(f"back-off needs 0 < initial <= maximum and factor >= 1, got initial={self.initial}, "
                             f"factor={self.factor}, maximum={self.maximum}")
        self._next = self.initial

    def next_delay(self) -> float:
        delay = self._next
        self._next = min(self._next * self.factor, self.maximum)
        return delay

    def reset(self) -> None:
        self._next = self.initial
