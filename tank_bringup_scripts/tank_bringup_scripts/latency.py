"""The loop's latency judged one way for the fleet and the benchmark (no rclpy): from each
level (its time [s]) to the first flow after it, with a deadline."""
from __future__ import annotations

import bisect
from collections.abc import Sequence


def judge_latencies(levels: Sequence[float], flows: Sequence[float], deadline: float,
                    horizon: float, after: Sequence[float] | None = None) -> tuple[list[float], list[tuple[float, str]]]:
    """The latency [s] from each level to the first flow after it (after ``after[i]`` for
    level i, e.g. the time it was published, when it may reach the judge after its flow: that
    latency is then <= 0), if one came within ``horizon`` s; and the levels that missed the
    ``deadline`` (<= ``horizon``) as (level time, what went wrong): a flow later than it, or
    no flow within ``horizon``."""
    flows = sorted(flows)
    latencies, missed = [], []
    for k, t in enumerate(levels):
        i = bisect.bisect_right(flows, t if after is None else after[k])
        if i < len(flows) and flows[i] - t <= horizon:
            latencies.append(flows[i] - t)
            if flows[i] - t > deadline:
                missed.append((t, f"flow {flows[i] - t:.3f} s after the level"))
        else:
            missed.append((t, f"no flow within {horizon} s of the level"))
    return latencies, missed
