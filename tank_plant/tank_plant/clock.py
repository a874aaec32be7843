"""The plant's clock server: which sample is due and what to publish, per clock mode (no rclpy).

The plant node feeds it its timers, its commands and its start requests, with the wall
time ``now`` [s, monotonic], and does what the returned :class:`Action` list says, in
order (publish /clock, publish the sample, re-arm the lockstep watchdog, stop). Sim time
is held in integer nanoseconds, converted from seconds as rclpy's ``Time`` and
``Duration`` do (``int(seconds * 1e9)``), so sample k is exactly k*T_s in every mode.

* ``realtime``: sample k = round((now - start)/T_s) on a wall timer; a late timer
  delays one sample and shifts none of the later ones (a skipped sample is not
  published).
* ``accelerated``: each tick of the wall timer advances sim time by ``clock_step``
  (capped at the next sample) and publishes /clock; a sample when it is reached.
* ``lockstep``: per sample, /clock = t_k and the sample; then the sample's command is
  awaited (at most ``step_timeout`` wall s, /clock repeated every CLOCK_REPEAT s meanwhile,
  since rclpy's clock subscriptions are best-effort) and the next sample follows it.

Sim-time modes start paused, on :meth:`ClockServer.start` (autostart or ``~/start``);
with a stop time, the sample at or after it is not published: the server finishes.
"""
from __future__ import annotations

import enum

CLOCK_MODES = ("realtime", "accelerated", "lockstep")
#: While waiting for a command in lockstep, /clock is published again this often [wall s].
CLOCK_REPEAT = 0.05
#: Nanoseconds per second, as rclpy converts.
NS = 1_000_000_000


def to_ns(seconds: float) -> int:
    """``seconds`` in integer nanoseconds, as rclpy's ``Time(seconds=...)`` converts."""
    return int(seconds * NS)


class Action(enum.Enum):
    CLOCK = "publish /clock = the present sim time"
    SAMPLE = "publish the present sample"
    AWAIT = "lockstep: a sample began and its command is awaited (re-arm the watchdog)"
    LATE = "lockstep: no command within step_timeout: going on without it"
    FINISH = "the stop time is reached: stop"


class ClockServer:
    """The clock of one plant (see the module docstring).

    ``mode`` one of :data:`CLOCK_MODES`; ``T_s`` the sample time [s]; ``stop_time`` [s]
    (0: none); ``step_timeout`` [wall s] (lockstep; may change between samples);
    ``clock_step`` [s of sim time] (accelerated); ``autostart``: a sim-time mode starts as
    soon as the node finds its peers connected (else only on ``~/start``)."""

    def __init__(self, mode: str, T_s: float, stop_time: float = 0.0, step_timeout: float = 1.0,
                 clock_step: float = 0.1, autostart: bool = True) -> None:
        if mode not in CLOCK_MODES:
            raise ValueError(f"clock_mode must be one of {', '.join(CLOCK_MODES)}, got {mode!r}")
        if not T_s > 0.0:
            raise ValueError(f"sample time must be > 0 s, got {T_s}")
        self.mode = mode
        self.T_s = T_s
        self.sample_ns = to_ns(T_s)
        self.stop_ns = to_ns(stop_time) if stop_time > 0.0 else None
        self.step_timeout = step_timeout
        self.clock_step_ns = to_ns(clock_step)
        self.autostart = autostart
        self.k = 0  #: index of the present sample
        self.sim_ns = 0  #: sim time of the present sample (accelerated: of the last /clock) [ns]
        self.running = mode == "realtime"  #: sim-time modes: started and not finished
        self.finished = False
        self.waiting_since = 0.0  #: lockstep: wall time the present sample began [s]
        self.clock_sent = 0.0  #: lockstep: wall time /clock was last published [s]
        self.wall_start = 0.0  #: realtime: wall time of sample 0 [s]

    @property
    def t(self) -> float:
        """Sim time [s] of the present sample."""
        return self.sim_ns / NS

    @property
    def previous_t(self) -> float:
        """Sim time [s] of the sample before the present one (the one a LATE action is about)."""
        return (self.sim_ns - self.sample_ns) / NS

    @property
    def lockstep(self) -> bool:
        return self.mode == "lockstep"

    @property
    def watchdog_period(self) -> float:
        """Lockstep: the watchdog fires this long [wall s] after a sample began, and again
        every as long while its command is awaited."""
        return min(CLOCK_REPEAT, self.step_timeout)

    def may_start(self) -> bool:
        """A sim-time mode that would start now on its own if its peers are connected."""
        return self.mode != "realtime" and self.autostart and not self.running and not self.finished

    def command_time(self, now: float) -> float:
        """The sim time [s] a command received at wall time ``now`` takes effect (realtime:
        the wall time since sample 0; else the present sample's)."""
        return now - self.wall_start if self.mode == "realtime" else self.t

    # -- events ------------------------------------------------------------------------
    def begin_realtime(self, now: float) -> list[Action]:
        """Realtime: sample 0 at wall time ``now``."""
        self.wall_start = now
        return [Action.SAMPLE]

    def on_realtime_timer(self, now: float) -> list[Action]:
        k = round((now - self.wall_start) / self.T_s)
        if k <= self.k:
            return []
        self.k, self.sim_ns = k, k * self.sample_ns
        return self._sample()

    def on_accelerated_timer(self) -> list[Action]:
        if not self.running:
            return []
        next_sample = (self.k + 1) * self.sample_ns
        self.sim_ns = min(self.sim_ns + self.clock_step_ns, next_sample)
        if self.sim_ns != next_sample:
            return [Action.CLOCK]
        self.k += 1
        return [Action.CLOCK, *self._sample()]

    def start(self, now: float) -> list[Action] | None:
        """Start a sim-time mode at wall time ``now``; None if it is running or finished."""
        if self.running or self.finished or self.mode == "realtime":
            return None
        self.running = True
        if self.lockstep:
            return self._begin_lockstep_sample(now)
        return [Action.CLOCK, Action.SAMPLE]

    def on_command(self, now: float) -> list[Action]:
        """A command was applied at wall time ``now``: in lockstep, the next sample."""
        if not (self.lockstep and self.running):
            return []
        return self._advance(now)

    def on_watchdog(self, now: float) -> list[Action]:
        """Lockstep, running: the command is late (go on without it), or /clock is due again."""
        if not (self.lockstep and self.running):
            return []
        if now - self.waiting_since >= self.step_timeout:
            return [Action.LATE, *self._advance(now)]
        if now - self.clock_sent > CLOCK_REPEAT:
            self.clock_sent = now
            return [Action.CLOCK]
        return []

    # -- transitions -------------------------------------------------------------------
    def _sample(self) -> list[Action]:
        """The present sample: published, unless it is at or after the stop time (then the
        server finishes, once)."""
        if self.finished:
            return []
        if self.stop_ns is not None and self.sim_ns >= self.stop_ns:
            self.finished, self.running = True, False
            return [Action.FINISH]
        return [Action.SAMPLE]

    def _begin_lockstep_sample(self, now: float) -> list[Action]:
        self.waiting_since = self.clock_sent = now
        return [Action.CLOCK, Action.SAMPLE, Action.AWAIT]

    def _advance(self, now: float) -> list[Action]:
        self.k += 1
        self.sim_ns = self.k * self.sample_ns
        actions = self._sample()
        return actions if actions == [Action.FINISH] else self._begin_lockstep_sample(now)
