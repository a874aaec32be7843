"""Timed solves and the summary of a time distribution.

Every controller time here is ``time.perf_counter`` around one
``controller.solve(...)`` call ("wall", what a node pays per sample, input checks
and result packing included); the ``solve_time`` field of the returned
:class:`~tank_mpc.settings.MPCSolution` (just the solver call) is kept beside it
("solver").
"""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from bench.problems import Problem
from tank_mpc.base import RecedingHorizonController

#: What ``MPCSolution.solver_status`` of the NMPC contains when IPOPT rescued a failed SQP solve.
RESCUE_STATUS = "ipopt rescue"


def summary(samples: Sequence[float] | np.ndarray, unit: str = "s", **extra: Any) -> dict[str, Any]:
    """n, median, p99 and max of ``samples`` (plus ``extra`` keys)."""
    a = np.asarray(samples, dtype=float)
    return {"unit": unit, "n": int(a.size), "median": float(np.median(a)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), **extra}


@dataclass
class SolveRecord:
    """Per-solve outcome of a sequence: wall and solver time [s], first move [m^3/s],
    success (False also for a fallback), whether a level slack was active, and the
    solver's status text (``MPCSolution.solver_status``)."""

    wall: list[float] = field(default_factory=list)
    solver: list[float] = field(default_factory=list)
    u0: list[float] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    slack: list[bool] = field(default_factory=list)
    status: list[str] = field(default_factory=list)

    def extend(self, other: SolveRecord) -> None:
        for name in ("wall", "solver", "u0", "success", "slack", "status"):
            getattr(self, name).extend(getattr(other, name))

    @property
    def failures(self) -> int:
        return int(len(self.success) - sum(self.success))

    @property
    def rescues(self) -> int:
        """Solves the NMPC's SQP could not finish from any start and IPOPT solved instead."""
        return sum(RESCUE_STATUS in status for status in self.status)


def median_ratios(record: SolveRecord, baseline: SolveRecord) -> dict[str, float]:
    """Median wall and solver time of ``record`` over those of ``baseline``, and both
    median wall times [s]."""
    return {"wall_median_ratio": float(np.median(record.wall) / np.median(baseline.wall)),
            "solver_median_ratio": float(np.median(record.solver) / np.median(baseline.solver)),
            "wall_median_s": float(np.median(record.wall)), "baseline_wall_median_s": float(np.median(baseline.wall))}


def _slack_active(levels: np.ndarray, h_min: float, h_max: float, tol: float = 1e-9) -> bool:
    """True if a predicted level x_1..x_N violates the level bounds (a slack is in use)."""
    x = levels[1:]
    return bool(x.size and (x.min() < h_min - tol or x.max() > h_max + tol))


@contextlib.contextmanager
def stdout_lines() -> Iterator[list[str]]:
    """The lines written to file descriptor 1 (C code included) inside the block; the
    list is filled when the block ends."""
    lines: list[str] = []
    sys.stdout.flush()
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+") as capture:
        os.dup2(capture.fileno(), 1)
        try:
            yield lines
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
            capture.seek(0)
            lines.extend(line.rstrip("\n") for line in capture if line.strip())


def solve_sequence(controller: RecedingHorizonController, problems: Sequence[Problem], cold: bool) -> SolveRecord:
    """Solve ``problems`` in order, each after ``reset()`` if ``cold`` (else warm-started
    from the previous one, starting from a reset controller)."""
    st = controller.settings
    record = SolveRecord()
    controller.reset()
    for problem in problems:
        if cold:
            controller.reset()
        args = problem.args()
        start = time.perf_counter()
        solution = controller.solve(*args)
        record.wall.append(time.perf_counter() - start)
        record.solver.append(solution.solve_time)
        record.u0.append(solution.u)
        record.success.append(solution.success)
        record.slack.append(_slack_active(solution.levels, st.h_min, st.h_max))
        record.status.append(solution.solver_status)
    return record


def repeat_sequence(make: Callable[[], RecedingHorizonController], problems: Sequence[Problem],
                    runs: int) -> SolveRecord:
    """``runs`` warm passes over ``problems``, each on a newly built controller."""
    record = SolveRecord()
    for _ in range(runs):
        record.extend(solve_sequence(make(), problems, cold=False))
    return record
