"""The tank's level after ``dt`` seconds at a constant net inflow, in closed form.

With s = sqrt(h) the level equation dh/dt = (q - k_v*sqrt(h)) / A(h) of
:func:`tank_plant.model.level_rate` separates:

    dt = (2*pi/k_v) * P(s) / (a - s) ds,   P(s) = s*(R2 + c*s^2)^2,  c = (R1 - R2)/h_max,  a = q/k_v,

(a^2 is the level at rest under q), and P(s)/(a - s) = -Q(s) + P(a)/(a - s) with the polynomial
Q(s) = (P(s) - P(a))/(s - a). So the time from s0 to s is exactly (2*pi/k_v)*(G(s) - G(s0)) with
G(s) = -R(s) - P(a)*ln|a - s|, R the antiderivative of Q, and the level after dt is the root of
G(s) = G(s0) + k_v*dt/(2*pi), found by Newton's method inside a bracket (bisection when a step
leaves it): in u = ln|a - s| when the level approaches a rest point a > 0 (there G is nearly
linear in u, dG/du = -P(s)), else in s. The result agrees with SUNDIALS' CVODES at rtol 1e-12
to about 1e-12 m, at a tenth of the CPU time of a CVODES call from Python (the plant of a fleet
integrates every tank twice per sample; docs/fleet.md, "Cost per tank-sample").

None means that the level meets a limit (0 or h_max) within dt; the simulator then
integrates with events (:class:`tank_plant.simulator.TankSimulator`).
"""
from __future__ import annotations

import math

from tank_plant.model import TankParameters

#: Newton iterations at most (it converges in 2-6 here; the bracket ends every case).
MAX_ITERATIONS = 100
#: Relative step at which the root is taken as found.
TOLERANCE = 4e-16


class _Antiderivative:
    """G(s) for one tank and one rest point a (see the module docstring)."""

    def __init__(self, params: TankParameters, a: float) -> None:
        c = (params.R1 - params.R2) / params.h_max
        self.p5, self.p3, self.p1 = c * c, 2.0 * c * params.R2, params.R2 * params.R2
        self.a = a
        self.Pa = self.P(a)

    def P(self, s: float) -> float:
        s2 = s * s
        return s * (self.p1 + s2 * (self.p3 + s2 * self.p5))

    def G(self, s: float, log_distance: float | None = None) -> float:
        """G(s); ``log_distance`` = ln|a - s| if known (exact where s is close to a)."""
        a = self.a
        r = s * (self.p5 * (s ** 4 / 5 + a * s ** 3 / 4 + a * a * s * s / 3 + a ** 3 * s / 2 + a ** 4)
                 + self.p3 * (s * s / 3 + a * s / 2 + a * a) + self.p1)
        if self.Pa == 0.0:
            return -r
        if log_distance is None:
            log_distance = math.log(abs(a - s))
        return -r - self.Pa * log_distance


def level_after(h0: float, q: float, dt: float, params: TankParameters) -> float | None:
    """The level [m] after ``dt`` [s] from ``h0`` in (0, h_max) at the constant net inflow
    ``q`` [m^3/s] (inlet flow plus disturbance), or None if it reaches 0 or h_max within dt."""
    if dt <= 0.0:
        return h0
    a = q / params.k_v
    s0 = math.sqrt(h0)
    if s0 == a:
        return h0
    g = _Antiderivative(params, a)
    step = params.k_v * dt / (2.0 * math.pi)  # G(s) - G(s0) at the level after dt
    s_top = math.sqrt(params.h_max)
    if a > 0.0:
        return _toward_rest(g, s0, step, s_top)
    return _emptying(g, s0, step)


def _toward_rest(g: _Antiderivative, s0: float, step: float, s_top: float) -> float | None:
    """a > 0: s moves monotonically toward a (never reaching it); in u = ln|a - s|."""
    a = g.a
    sign = 1.0 if a > s0 else -1.0  # a - s = sign*exp(u)
    u0 = math.log(abs(a - s0))
    target = g.G(s0, u0) + step
    # The limit on the way: the top when rising toward a rest point above it.
    if sign > 0.0 and a > s_top and g.G(s_top) <= target:
        return None
    # f(u) = G(s(u)) - target falls as u grows (df/du = -P(s) < 0); u goes down from u0 as s nears a.
    hi = u0  # f(hi) = -step < 0
    lo = math.log(a - s_top) if sign > 0.0 and a > s_top else -math.inf  # f(lo) > 0: the top
    u = u0 - step / g.P(s0)
    for _ in range(MAX_ITERATIONS):
        if not lo < u < hi:
            u = 0.5 * (lo + hi) if math.isfinite(lo) else hi - 1.0
        s = a - sign * math.exp(u)
        f = g.G(s, u) - target
        if f > 0.0:
            lo = u
        else:
            hi = u
        slope = -g.P(s)
        new = u - f / slope
        if abs(new - u) <= TOLERANCE * max(1.0, abs(u)) or f == 0.0:
            u = new
            break
        u = new
    s = a - sign * math.exp(u)
    h = s * s
    return h if 0.0 < h < s_top * s_top else None


def _emptying(g: _Antiderivative, s0: float, step: float) -> float | None:
    """a <= 0: s falls toward 0 (reached in finite time); in s."""
    target = g.G(s0) + step
    if g.G(0.0) <= target:
        return None
    lo, hi = 0.0, s0  # f(lo) > 0, f(hi) = -step < 0 (f falls with s)
    s = s0 + step * (g.a - s0) / g.P(s0)
    for _ in range(MAX_ITERATIONS):
        if not lo < s < hi:
            s = 0.5 * (lo + hi)
        f = g.G(s) - target
        if f > 0.0:
            lo = s
        else:
            hi = s
        slope = g.P(s) / (g.a - s)
        new = s - f / slope if slope != 0.0 else 0.5 * (lo + hi)
        if abs(new - s) <= TOLERANCE * s or f == 0.0:
            s = new
            break
        s = new
    h = s * s
    return h if h > 0.0 else None
