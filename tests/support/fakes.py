"""A plant and an estimator played by the test through its :class:`Probe`, so a test can
send what a real node never sends (NaN, bursts, silence) or test one node alone."""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from support.limits import TANK, steady_flow
from support.probe import Probe
from tank_plant.estimate import StateEstimate
from tank_plant.modes import DESIGN_MODELS
from tank_plant.process import PlantProcess, ValveSettings

#: The fake plant's valve never goes to its fail-safe flow: the test decides what is sent.
NO_FAILSAFE = ValveSettings(initial_flow=None, command_timeout=1e9, failsafe_flow=TANK.q_min)


@dataclass
class FakePlant:
    """The plant's side of the sampling protocol, played by the test on wall time.

    Every ``T_s`` wall seconds: apply the last command received (from the previous sample
    on), integrate the tank (:class:`tank_plant.process.PlantProcess`, the plant node's
    own process model, with the tank of tank.yaml sampled at ``T_s``) and publish
    ``applied_inlet_flow``, then what ``measure(k, level)`` returns on ``level`` (by default
    the true level; a list of values to publish, e.g. a NaN, or none at all).
    ``silent(k)`` True publishes nothing (no flow either)."""

    probe: Probe
    T_s: float
    h0: float = TANK.h_L
    measure: Callable[[int, float], list[float]] | None = None
    silent: Callable[[int], bool] | None = None
    commands: list[float] = field(default_factory=list)
    true_levels: list[float] = field(default_factory=list)
    sample_walls: list[float] = field(default_factory=list)  # wall time sample k was published

    def __post_init__(self) -> None:
        self.process = PlantProcess(TANK.replace(T_s=self.T_s), self.h0, NO_FAILSAFE)
        self.pub_flow = self.probe.publisher("/tank/applied_inlet_flow", Float64)
        self.pub_level = self.probe.publisher("/tank/level", Float64)
        self.probe.subscribe("/tank/inlet_flow", Float64, callback=self._on_command)
        self._command: float | None = None
        self.k = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lock = threading.Lock()

    def _on_command(self, msg: Float64) -> None:
        with self.lock:
            self._command = msg.data
            self.commands.append(msg.data)

    def connected(self) -> bool:
        return self.pub_level.get_subscription_count() > 0 and self.pub_flow.get_subscription_count() > 0

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(5.0)

    @property
    def level(self) -> float:
        return self.process.tank.h

    def _run(self) -> None:
        start = time.monotonic()
        while not self._stop.is_set():
            t_k = self.k * self.T_s
            with self.lock:
                command = self._command
            if command is not None and self.k > 0:
                self.process.command(command, (self.k - 1) * self.T_s)
            sample = self.process.sample(t_k)
            self.true_levels.append(sample.true_level)
            self.sample_walls.append(time.monotonic())
            if not (self.silent and self.silent(self.k)):
                values = [sample.measured_level] if self.measure is None else self.measure(self.k, sample.true_level)
                self.pub_flow.publish(Float64(data=sample.applied_flow))
                for v in values:
                    self.pub_level.publish(Float64(data=float(v)))
            self.k += 1
            delay = start + self.k * self.T_s - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)


class FakeEstimator:
    """Publishes ``state_estimate`` every ``T_s`` wall seconds: a constant level and
    disturbance for every design model, and the last commanded inlet flow as the applied
    flow (a controller test without an estimator or a plant)."""

    def __init__(self, probe: Probe, T_s: float, level: float = TANK.h_L, disturbance: float = 0.0) -> None:
        self.probe, self.T_s, self.level, self.disturbance = probe, T_s, level, disturbance
        self.initial_flow = steady_flow(level)  # the applied flow before the first command
        self.flow = self.initial_flow
        self.commands: list[float] = []
        self.pub = probe.publisher("/tank/state_estimate", JointState)
        probe.subscribe("/tank/inlet_flow", Float64, callback=self._on_command)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _on_command(self, msg: Float64) -> None:
        self.commands.append(msg.data)
        self.flow = msg.data

    def connected(self) -> bool:
        return self.pub.get_subscription_count() > 0

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5.0)

    def _run(self) -> None:
        start, k = time.monotonic(), 0
        while not self._stop.is_set():
            estimate = StateEstimate(dict.fromkeys(DESIGN_MODELS, self.level),
                                     dict.fromkeys(DESIGN_MODELS, self.disturbance), self.flow)
            names, values = zip(*estimate.fields())
            self.pub.publish(JointState(name=list(names), position=list(values)))
            k += 1
            self._stop.wait(max(0.0, start + k * self.T_s - time.monotonic()))
