"""When the controller solves a sample on wall time: a plain class, no rclpy.

On wall time (real time, no /clock) the controller is not driven by a sample timer of
its own but by the estimates, which arrive once per sample T_s [s], each about when the
plant's sample was taken: the schedule follows the plant's clock, whatever it is.
"""
from __future__ import annotations


class WallSampleSchedule:
    r"""Which sample an estimate belongs to, and when a sample without one is due.

    An estimate arriving at wall time ``now`` [s] belongs to sample
    n = round((now - phase)/T_s) (n = 0 for the first) and re-sets the phase to its own
    arrival, phase = now - n*T_s. Sample n is solved once: on its estimate, or, if none
    has come by its deadline phase + n*T_s + ``estimate_wait``, then, with the last
    estimate (whose age the supervisor judges). After a stall of the process longer than
    a sample, the deadline solves the sample of the present instant, not every missed one.
    """

    def __init__(self, T_s: float, estimate_wait: float) -> None:
        if not T_s > 0.0:
            raise ValueError(f"sample time must be > 0 s, got {T_s}")
        self.T_s = T_s
        self.estimate_wait = estimate_wait  #: [s], may change between samples
        self.phase: float | None = None  #: wall time [s] at which sample 0's estimate came
        self.sample = -1  #: index of the last sample solved

    def on_estimate(self, now: float) -> bool:
        """An estimate arrived at ``now`` [s]: True if its sample is to be solved now (it
        has not been solved yet)."""
        n = 0 if self.phase is None else round((now - self.phase) / self.T_s)
        self.phase = now - n * self.T_s
        if n > self.sample:
            self.sample = n
            return True
        return False

    def on_deadline(self, now: float) -> None:
        """The deadline passed at ``now`` [s] without an estimate: the sample due now (the
        next one, or after a stall the one of the present instant) is to be solved; it
        counts as solved."""
        due_now = round((now - self.estimate_wait - self.phase) / self.T_s)
        self.sample = max(self.sample + 1, due_now)

    def deadline(self) -> float:
        """Wall time [s] of the next deadline: phase + (n + 1)*T_s + estimate_wait, n the
        last sample solved. Only after the first estimate."""
        if self.phase is None:
            raise ValueError("no deadline before the first estimate")
        return self.phase + (self.sample + 1) * self.T_s + self.estimate_wait
