"""Level reference with preview: a piecewise-constant profile of breakpoints.

A profile is a sorted list of (time [s], level [m]) points; between points the
reference holds the value of the last point at or before ``t`` (before the first
point: the first value). This is how set-point schedules of process plants are
written, and it makes a step a single point. The controllers use the preview
r_k = r(t + k*T_s), k = 0..N-1.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Sequence

import numpy as np

#: Two breakpoint times closer than this [s] are the same instant.
TIME_RESOLUTION = 1e-9
#: A reference trajectory may have at most this many points; a serialized message larger than
#: MAX_TRAJECTORY_BYTES (a generous bound for that many one-level points) is refused unread.
MAX_TRAJECTORY_POINTS = 10_000
MAX_TRAJECTORY_BYTES = 4096 + 128 * MAX_TRAJECTORY_POINTS


def trajectory_profile(base: float, points: Sequence[tuple[float, Sequence[float]]]) -> "ReferenceProfile":
    """The profile of a trajectory message: point i at ``base`` + its time from start [s],
    its level ``positions[0]`` [m]. ``points``: (time from start [s], positions) per point.
    Raises ValueError with the reason the trajectory cannot be used (too many points, none,
    a point without a finite level, times not increasing); the caller keeps its reference."""
    if len(points) > MAX_TRAJECTORY_POINTS:
        raise ValueError(f"{len(points)} points, more than {MAX_TRAJECTORY_POINTS}")
    if not points:
        raise ValueError("it has no points")
    times, levels = [], []
    for offset, positions in points:
        level = float(positions[0]) if len(positions) else math.nan
        if not math.isfinite(level):
            raise ValueError("a point without a finite positions[0] (level)")
        times.append(base + offset)
        levels.append(level)
    return ReferenceProfile(times, levels)


class ReferenceProfile:
    """Piecewise-constant reference r(t) [m] given by ``times`` [s] and ``levels`` [m]."""

    def __init__(self, times: Sequence[float], levels: Sequence[float]) -> None:
        times, levels = [float(t) for t in times], [float(v) for v in levels]
        if not times or len(times) != len(levels):
            raise ValueError(f"a reference needs as many times as levels, at least one, got {len(times)} and {len(levels)}")
        if not all(math.isfinite(v) for v in times + levels):
            raise ValueError("reference times and levels must be finite")
        if any(b - a < TIME_RESOLUTION for a, b in zip(times, times[1:])):
            raise ValueError("reference times must be strictly increasing (no duplicates)")
        self.times, self.levels = times, levels

    @classmethod
    def constant(cls, level: float) -> "ReferenceProfile":
        return cls([0.0], [level])

    def value(self, t: float) -> float:
        i = bisect.bisect_right(self.times, t + TIME_RESOLUTION) - 1
        return self.levels[max(i, 0)]

    def preview(self, t: float, N: int, T_s: float) -> np.ndarray:
        """r(t + k*T_s) for k = 0..N-1."""
        return np.array([self.value(t + k * T_s) for k in range(N)])

    def clipped(self, low: float, high: float) -> "ReferenceProfile":
        """The same profile with every level clipped into [low, high]."""
        return ReferenceProfile(self.times, [min(max(v, low), high) for v in self.levels])
