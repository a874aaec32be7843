"""Accurate simulator of the conical tank with its physical limits.

The level follows the continuous ODE of :func:`tank_plant.model.level_rate`,
integrated with an adaptive method (by default SUNDIALS' CVODES through CasADi, from
the same ``level_rate``, Adams, rtol 1e-12), never with the Euler formula of the design
model. Physical limits:

* empty tank (h = 0): no outflow; the level stays 0 while the net inflow
  q_in + d is not positive;
* overflow (h = h_max): the excess spills; the level stays h_max while
  q_in + d >= k_v*sqrt(h_max).

An optional unmeasured inlet-flow disturbance ``d(t)`` [m^3/s] (constant or a
function of time, e.g. a piecewise-constant :class:`DisturbanceProfile`) adds to the inflow, and optional Gaussian measurement noise
with standard deviation ``noise_std`` [m] (seeded) is added to the measured level,
which a level sensor reports within its range [0, h_max].

Under a constant inflow the level is monotone in time (a scalar autonomous ODE), so a
stretch of constant q_in + d that starts and ends strictly inside (0, h_max) never met a
limit: CVODES integrates it in one call. A stretch that reaches a limit, and any
disturbance given as a plain function (no known instants where it changes), go to
scipy's ``solve_ivp`` (DOP853 with terminal events at the limits), imported only then.
"""
from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tank_plant.exact_level import level_after
from tank_plant.model import TankParameters, level_rate

Disturbance = float | Callable[[float], float]


@dataclass(frozen=True)
class DisturbanceProfile:
    """A piecewise-constant inflow disturbance: d(t) = ``values[i]`` [m^3/s] for
    ``times[i]`` <= t < ``times[i+1]`` (the last value holds on), d(t) = 0 before
    ``times[0]`` [s]. ``times`` strictly increasing and >= 0; no entries: d = 0."""

    times: tuple[float, ...] = ()
    values: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        times, values = tuple(float(t) for t in self.times), tuple(float(v) for v in self.values)
        if len(times) != len(values):
            raise ValueError(f"disturbance profile: times and values must have the same length, "
                             f"got {len(times)} and {len(values)}")
        if not all(math.isfinite(t) and t >= 0.0 for t in times):
            raise ValueError(f"disturbance profile: times must be finite and >= 0 s, got {list(times)}")
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"disturbance profile: times must be strictly increasing, got {list(times)}")
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"disturbance profile: values must be finite, got {list(values)}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "values", values)

    @classmethod
    def from_lists(cls, times: Sequence[float], values: Sequence[float]) -> "DisturbanceProfile":
        return cls(tuple(times), tuple(values))

    def __call__(self, t: float) -> float:
        i = bisect.bisect_right(self.times, t)
        return self.values[i - 1] if i > 0 else 0.0

    def plus_step(self, value: float, start: float) -> "DisturbanceProfile":
        """d(t) = ``value`` for t >= ``start`` (0 before) plus this profile, as one profile."""
        times = sorted(set(self.times) | {float(start)})
        return DisturbanceProfile(tuple(times), tuple((value if t >= start else 0.0) + self(t) for t in times))

    def next_change(self, t: float) -> float:
        """The first instant after ``t`` at which d changes (inf: none)."""
        i = bisect.bisect_right(self.times, t)
        return self.times[i] if i < len(self.times) else math.inf


#: Integration methods: CasADi's CVODES, the closed form of :mod:`tank_plant.exact_level`
#: (a stretch that meets a limit goes to DOP853 with events, as with CVODES), or one of scipy's
#: ``solve_ivp`` (for every stretch).
CVODES = "cvodes"
EXACT = "exact"
SCIPY_METHODS = ("DOP853", "Radau", "RK45", "BDF", "LSODA")


@dataclass(frozen=True)
class IntegratorSettings:
    """Relative and absolute tolerance, and the method (:data:`CVODES` or a scipy method)."""

    rtol: float = 1e-12
    atol: float = 1e-14
    method: str = CVODES

    def __post_init__(self) -> None:
        if not 0.0 < self.rtol <= 1e-8:
            raise ValueError(f"integrator rtol must lie in (0, 1e-8], got {self.rtol}")
        if not self.atol > 0.0:
            raise ValueError(f"integrator atol must be > 0, got {self.atol}")
        if self.method not in (CVODES, EXACT, *SCIPY_METHODS):
            raise ValueError(f"integrator method must be one of {(CVODES, EXACT, *SCIPY_METHODS)}, got {self.method!r}")


def cvodes_integrator(params: TankParameters, settings: IntegratorSettings) -> ca.Function:
    """h(tau = 1) of dh/dtau = dt*level_rate(h, q, params) from h(0) = x0, with p = [q, dt]:
    the level after ``dt`` seconds at the constant inflow q [m^3/s]. Adams (the tank is not
    stiff): at the default tolerances within 1e-11 m of a Radau integration at rtol 1e-13,
    in about 0.3 ms a sample (DOP853 in scipy: 1.3 ms)."""
    h, q, dt = ca.SX.sym("h"), ca.SX.sym("q"), ca.SX.sym("dt")
    return ca.integrator("tank", "cvodes", {"x": h, "p": ca.vertcat(q, dt), "ode": dt * level_rate(h, q, params)},
                         0.0, 1.0, {"reltol": settings.rtol, "abstol": settings.atol, "linear_multistep_method": "adams",
                                    "show_eval_warnings": False})


class TankSimulator:
    """The plant: integrates the tank from ``t`` to ``t + duration`` at a constant inlet flow.

    ``h0`` initial level [m]; ``disturbance`` inflow disturbance [m^3/s] (float or
    ``d(t)``); ``noise_std`` measurement noise [m]; ``seed`` of the noise.
    """

    def __init__(
        self,
        params: TankParameters,
        h0: float,
        disturbance: Disturbance = 0.0,
        noise_std: float = 0.0,
        seed: int | None = None,
        integrator: IntegratorSettings = IntegratorSettings(),
        t0: float = 0.0,
    ) -> None:
        if not math.isfinite(h0) or not 0.0 <= h0 <= params.h_max:
            raise ValueError(f"initial level must lie in [0, h_max] = [0, {params.h_max}] m, got {h0}")
        if not math.isfinite(noise_std) or noise_std < 0.0:
            raise ValueError(f"noise_std must be a finite number >= 0, got {noise_std}")
        self.params = params
        self.integrator = integrator
        self._cvodes = cvodes_integrator(params, integrator) if integrator.method == CVODES else None
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng(seed)
        self._disturbance = disturbance
        self.t = float(t0)
        self.h = float(h0)
        self.spilled_volume = 0.0  # m^3 that overflowed

    def disturbance(self, t: float) -> float:
        return float(self._disturbance(t)) if callable(self._disturbance) else float(self._disturbance)

    def set_disturbance(self, disturbance: Disturbance) -> None:
        """From now on, the inflow disturbance is ``disturbance`` [m^3/s] (float or d(t))."""
        self._disturbance = disturbance

    def _constant_until(self, t: float) -> float | None:
        """Until when d is constant from ``t`` on (inf: for ever); None: unknown (a plain function)."""
        if isinstance(self._disturbance, DisturbanceProfile):
            return self._disturbance.next_change(t)
        return None if callable(self._disturbance) else math.inf

    def measure(self) -> float:
        """Measured level y = h + v [m], within the sensor range [0, h_max]."""
        y = self.h
        if self.noise_std > 0.0:
            y += float(self._rng.normal(0.0, self.noise_std))
        return min(max(y, 0.0), self.params.h_max)

    def step(self, q_in: float, duration: float) -> float:
        """Apply ``q_in`` [m^3/s] for ``duration`` [s]; return the level at the end."""
        if not math.isfinite(q_in):
            raise ValueError(f"inlet flow must be finite, got {q_in}")
        if not math.isfinite(duration) or duration < 0.0:
            raise ValueError(f"duration must be finite and >= 0, got {duration}")
        p = self.params
        t, t_end = self.t, self.t + duration
        q_full = p.k_v * math.sqrt(p.h_max)
        while t_end - t > 1e-12:
            net_in = q_in + self.disturbance(t)
            if self.h <= 0.0 and net_in <= 0.0:
                t = self._hold(t, t_end, lambda s: q_in + self.disturbance(s), rising=True)
                self.h = 0.0
                continue
            if self.h >= p.h_max and net_in >= q_full:
                t_prev = t
                t = self._hold(t, t_end, lambda s: q_in + self.disturbance(s) - q_full, rising=False)
                self.spilled_volume += self._spill(q_in, q_full, t_prev, t)
                self.h = p.h_max
                continue
            t = self._integrate(q_in, t, t_end)
        self.t = t_end
        return self.h

    def _integrate(self, q_in: float, t: float, t_end: float) -> float:
        """Integrate from ``t`` towards ``t_end``; return the time reached (a limit, a change of
        the disturbance, or ``t_end``)."""
        until = self._constant_until(t)
        closed_form = self.integrator.method == EXACT
        if (self._cvodes is not None or closed_form) and until is not None and 0.0 < self.h < self.params.h_max:
            t_next = min(until, t_end)
            q = q_in + self.disturbance(t)
            if closed_form:
                h = level_after(self.h, q, t_next - t, self.params)
                h = math.nan if h is None else h
            else:
                try:
                    h = float(self._cvodes(x0=self.h, p=[q, t_next - t])["xf"])
                except RuntimeError:  # CVODES failed: the adaptive Runge-Kutta below decides
                    h = math.nan
            if 0.0 < h < self.params.h_max:  # monotone, so no limit was met on the way
                self.h = h
                return t_next
            t_end = t_next
        return self._integrate_with_events(q_in, t, t_end)

    def _integrate_with_events(self, q_in: float, t: float, t_end: float) -> float:
        from scipy.integrate import solve_ivp  # only here: scipy takes about 0.7 s to import

        p = self.params
        method = "DOP853" if self.integrator.method in (CVODES, EXACT) else self.integrator.method

        def rhs(s: float, y: np.ndarray) -> list[float]:
            h = min(max(y[0], 0.0), p.h_max)
            return [float(level_rate(h, q_in + self.disturbance(s), p))]

        def empty(s: float, y: np.ndarray) -> float:
            return y[0]

        def full(s: float, y: np.ndarray) -> float:
            return y[0] - p.h_max

        empty.terminal, empty.direction = True, -1
        full.terminal, full.direction = True, 1
        sol = solve_ivp(
            rhs, (t, t_end), [self.h], method=method,
            rtol=self.integrator.rtol, atol=self.integrator.atol, events=(empty, full),
        )
        if sol.status < 0:
            raise RuntimeError(f"plant integration failed: {sol.message}")
        self.h = min(max(float(sol.y[0, -1]), 0.0), p.h_max)
        if sol.status == 1:  # hit a limit: snap to it
            self.h = 0.0 if sol.t_events[0].size else p.h_max
        return float(sol.t[-1])

    def _hold(self, t: float, t_end: float, net: Callable[[float], float], rising: bool) -> float:
        """Stay at a limit until the net flow ``net(s)`` changes sign, or until ``t_end``."""
        if not callable(self._disturbance):
            return t_end
        grid = np.linspace(t, t_end, 65)
        for a, b in zip(grid[:-1], grid[1:]):
            if (net(b) > 0.0) if rising else (net(b) < 0.0):
                for _ in range(60):  # bisection to the instant the limit is left
                    m = 0.5 * (a + b)
                    if (net(m) > 0.0) if rising else (net(m) < 0.0):
                        b = m
                    else:
                        a = m
                return b
        return t_end

    def _spill(self, q_in: float, q_full: float, t0: float, t1: float) -> float:
        if t1 <= t0:
            return 0.0
        grid = np.linspace(t0, t1, 33)
        excess = [max(q_in + self.disturbance(s) - q_full, 0.0) for s in grid]
        return float(np.trapezoid(excess, grid))
