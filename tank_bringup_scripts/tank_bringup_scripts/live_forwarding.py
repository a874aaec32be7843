"""When the live view forwards a tank's messages on wall time: after the tank's sample, not in it.

A sample's critical path is level -> estimate -> flow, a few ms from the plant's tick. A view
that forwards each message as it arrives wakes its own threads (rclpy's executor, the SDK's)
and its clients at that very instant, on the loop's cores. So the view holds a tank's
messages and forwards them together DELAY s after the tank's flow has come (the loop's
part of the sample is done, its predictions and statuses are out), and, for a tank whose
flow has not come for IDLE_SAMPLES sample times (no controller, or before its first
sample), once that long has passed since its last forwarding. No rclpy here: the policy,
apart from the node that holds the messages (:mod:`tank_bringup_scripts.live`).
"""
from __future__ import annotations

import math

#: After a tank's flow, the view forwards its messages this much later [s].
DELAY = 0.02
#: A tank whose flow has not come for this many sample times is forwarded without it.
IDLE_SAMPLES = 2


class ForwardSchedule:
    """Which tanks' held messages are due (:meth:`due`), and when to look next (:meth:`next_time`);
    times are monotonic seconds."""

    def __init__(self, namespaces: list[str], sample_time: float, now: float, delay: float = DELAY) -> None:
        if not (sample_time > 0.0 and delay >= 0.0):
            raise ValueError(f"sample_time must be > 0 and delay >= 0, got {sample_time!r} and {delay!r}")
        self.delay = delay
        self.idle = IDLE_SAMPLES * sample_time + delay
        self._due: dict[str, float] = {}
        self._last = {ns: now for ns in namespaces}

    def flow(self, namespace: str, now: float) -> None:
        """The tank's flow has come at ``now``: its messages are due ``delay`` s later (an earlier
        due time stays)."""
        self._due.setdefault(namespace, now + self.delay)

    def next_time(self) -> float:
        """When the next tank falls due, if no flow comes before."""
        idle = [t + self.idle for ns, t in self._last.items() if ns not in self._due]
        return min([*self._due.values(), *idle, math.inf])

    def due(self, now: float) -> list[str]:
        """The tanks due at ``now``, taken as forwarded at ``now``."""
        out = [ns for ns, last in self._last.items() if self._due.get(ns, last + self.idle) <= now]
        for ns in out:
            self._due.pop(ns, None)
            self._last[ns] = now
        return out
