"""The simulated process behind the plant node: tank, inlet valve, sampling (no rclpy).

The valve applies the last valid command, clipped into [q_min, q_max]; a
non-finite command is ignored. When no valid command has arrived for
``command_timeout`` seconds the valve moves to ``failsafe_flow`` (default 0:
the inlet closes), at exactly that instant, until the next valid command.
:meth:`PlantProcess.sample` returns what the plant publishes at a sample: the
measured and true levels and the mean inlet flow applied since the previous
sample (the input the estimator must propagate with).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from collections.abc import Mapping
from typing import Any

from tank_plant.model import TankParameters, steady_state_flow
from tank_plant.params import load_config, require
from tank_plant.simulator import Disturbance, IntegratorSettings, TankSimulator


def resting_flow(h: float, disturbance: float, params: TankParameters) -> float:
    """The valve's flow that holds ``h`` [m] at rest together with the unmeasured
    ``disturbance`` [m^3/s]: k_v*sqrt(h) - d, clipped into [q_min, q_max] (where no valve
    flow can hold ``h``, the nearest one)."""
    return min(max(float(steady_state_flow(h, params)) - disturbance, params.q_min), params.q_max)


@dataclass(frozen=True)
class ValveSettings:
    """``initial_flow`` [m^3/s] (None: :func:`resting_flow` at the initial level);
    ``command_timeout`` [s] (> 0); ``failsafe_flow`` [m^3/s] within the input bounds."""

    initial_flow: float | None
    command_timeout: float
    failsafe_flow: float

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any], source: str = "parameters") -> "ValveSettings":
        """From the plant's parameters (``initial_flow`` < 0: None)."""
        initial = require(values, "initial_flow", float, source)
        return cls(initial_flow=None if initial < 0.0 else initial,
                   command_timeout=require(values, "command_timeout", float, source),
                   failsafe_flow=require(values, "failsafe_flow", float, source))

    def check(self, params: TankParameters) -> None:
        if not math.isfinite(self.command_timeout) or self.command_timeout <= 0.0:
            raise ValueError(f"command_timeout must be > 0 s, got {self.command_timeout}")
        if not params.q_min <= self.failsafe_flow <= params.q_max:
            raise ValueError(f"failsafe_flow must lie in [{params.q_min}, {params.q_max}] m^3/s, got {self.failsafe_flow}")
        if self.initial_flow is not None and not params.q_min <= self.initial_flow <= params.q_max:
            raise ValueError(f"initial_flow must lie in [{params.q_min}, {params.q_max}] m^3/s, got {self.initial_flow}")


def load_valve_settings(*paths) -> ValveSettings:
    """The valve settings of the plant's parameter files (default: config/plant.yaml)."""
    return load_config(ValveSettings.from_mapping, "tank_plant", "plant.yaml", paths)


@dataclass(frozen=True)
class Sample:
    t: float
    measured_level: float
    true_level: float
    applied_flow: float  # mean over the interval since the previous sample [m^3/s]


class PlantProcess:
    """Tank plus valve, advanced in time by :meth:`advance_to`."""

    def __init__(self, params: TankParameters, h0: float, valve: ValveSettings, disturbance: Disturbance = 0.0,
                 noise_std: float = 0.0, seed: int | None = None, t0: float = 0.0,
                 integrator: IntegratorSettings = IntegratorSettings()) -> None:
        valve.check(params)
        self.params, self.valve = params, valve
        self.tank = TankSimulator(params, h0, disturbance=disturbance, noise_std=noise_std, seed=seed, t0=t0,
                                  integrator=integrator)
        self.flow = resting_flow(h0, self.tank.disturbance(t0), params) if valve.initial_flow is None \
            else valve.initial_flow
        self.last_command_time = t0
        self.failsafe_active = False
        self.commands_applied = 0  # valid commands, clipped or not
        self.commands_clamped = 0
        self.commands_ignored = 0
        self._volume_in = 0.0
        self._sample_start = t0
        self._flow_changed = False  # in the current sample interval

    @property
    def t(self) -> float:
        return self.tank.t

    def command(self, value: float, t: float) -> str | None:
        """A command [m^3/s] received at ``t``: applied (clipped) from ``t`` on. Returns
        the reason if it was ignored or clipped, else None."""
        self.advance_to(t)
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            self.commands_ignored += 1
            return f"ignored non-finite inlet flow command {value!r}"
        p = self.params
        clipped = min(max(float(value), p.q_min), p.q_max)
        self._set_flow(clipped)
        self.commands_applied += 1
        self.last_command_time = t
        self.failsafe_active = False
        if clipped != value:
            self.commands_clamped += 1
            return f"clipped inlet flow command {value!r} to {clipped} (bounds [{p.q_min}, {p.q_max}] m^3/s)"
        return None

    def advance_to(self, t: float) -> None:
        """Integrate to ``t``, switching to the fail-safe flow when commands time out."""
        while self.tank.t < t - 1e-12:
            deadline = self.last_command_time + self.valve.command_timeout
            if not self.failsafe_active and deadline <= t:
                self._apply(deadline - self.tank.t)
                self.failsafe_active = True
                self._set_flow(self.valve.failsafe_flow)
                continue
            self._apply(t - self.tank.t)

    def _set_flow(self, flow: float) -> None:
        if flow != self.flow and self.tank.t > self._sample_start:
            self._flow_changed = True
        self.flow = flow

    def _apply(self, duration: float) -> None:
        if duration <= 0.0:
            return
        self.tank.step(self.flow, duration)
        self._volume_in += self.flow * duration

    def sample(self, t: float) -> Sample:
        """Advance to ``t`` and sample: measured and true level, mean applied flow."""
        self.advance_to(t)
        span = t - self._sample_start
        # The exact value when the flow was constant; else the mean (the same volume).
        applied = self._volume_in / span if self._flow_changed and span > 0.0 else self.flow
        self._volume_in, self._sample_start, self._flow_changed = 0.0, t, False
        return Sample(t=t, measured_level=self.tank.measure(), true_level=self.tank.h, applied_flow=applied)
