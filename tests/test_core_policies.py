"""Core: the policies the nodes and the offline loop share, without rclpy: the controller's
supervisor (fallback chain, safe input, bumpless switch), the estimator's sample pairing and
the plant's valve (fail-safe, bad commands). Every expected number follows from the
packages' YAML files (tank.yaml, controller.yaml, estimator.yaml, plant.yaml)."""
import dataclasses
import math

import numpy as np
import pytest

from support.limits import CONTROLLER_DEFAULTS, DQ_MAX, ESTIMATOR_DEFAULTS, H_MAX, MPC, Q_MAX, Q_MIN, T_S, TANK, \
    TOL, VALVE, steady_flow
from tank_estimator.estimators import make_estimators
from tank_estimator.filters import load_estimator_tuning
from tank_estimator.pairing import FLOW_TOLERANCE, SamplePairing
from tank_mpc.base import RecedingHorizonController
from tank_mpc.lmpc import LMPC
from tank_mpc.ltv import LTVMPC
from tank_mpc.reference import ReferenceProfile
from tank_mpc.schedule import WallSampleSchedule
from tank_mpc.supervisor import ERROR, OK, WARN, ControllerSupervisor
from tank_plant.estimate import StateEstimate
from tank_plant.process import PlantProcess
from tank_plant.ros.graph import FirstDelivery

TUNING = load_estimator_tuning()
N = MPC.N
TIMEOUT = CONTROLLER_DEFAULTS["estimate_timeout"]  # [s]
WAIT = ESTIMATOR_DEFAULTS["input_wait"]  # [s]


def clip(u, u_prev):
    """u into [q_min, q_max] and u_prev + [dq_min, dq_max], written out (the rules of SPEC section 3)."""
    return min(max(u, Q_MIN, u_prev + MPC.dq_min), Q_MAX, u_prev + MPC.dq_max)


def estimate(h_nl, d_nl=0.0, h_lin=None, d_lin=None, flow=None):
    return StateEstimate({"nonlinear": h_nl, "linear": h_nl if h_lin is None else h_lin},
                         {"nonlinear": d_nl, "linear": d_nl if d_lin is None else d_lin}, flow)


# -- the controller's supervisor -------------------------------------------------------------

class Scripted(RecedingHorizonController):
    """A controller whose solves return ``plans`` in turn (None: the solve fails), then fail;
    the base class's fallback (the shifted previous plan) is the real one."""

    name = "scripted"

    def __init__(self, plans=()):
        super().__init__(TANK, MPC)
        self.plans, self.calls = list(plans), []

    def _solve(self, x0, u_prev, d, r):
        self.calls.append((x0, u_prev, d))
        plan = self.plans.pop(0) if self.plans else None
        if plan is None:
            return None
        inputs = np.asarray(plan, dtype=float)
        return self._result(inputs, self.predict(x0, inputs, d), u_prev, success=True, status="optimal",
                            solver_status="scripted", iterations=1, cost=0.0, solve_time=0.0)

    def predict(self, x0, inputs, d):
        return np.full(inputs.size + 1, x0)

    def _reset_solver(self):
        pass


def supervisor(mode="nmpc", settings=MPC, reference=1.6, **stand_ins):
    sup = ControllerSupervisor(TANK, settings, mode, estimate_timeout=TIMEOUT)
    sup.controllers.update(stand_ins)
    if reference is not None:
        assert sup.set_reference(ReferenceProfile.constant(reference)) == ""
    return sup


def test_failed_solve_shifts_the_plan_then_the_other_controller_then_recovers():
    plan = [0.05, 0.055, 0.065, 0.09, 0.085, 0.07, 0.06, 0.05, 0.04, 0.045]  # 0.09: a step above dq_max
    assert len(plan) == N
    again = [0.03] * N
    nmpc = Scripted([plan] + [None] * N + [again])
    sup = supervisor("nmpc", nmpc=nmpc)
    e_kw = dict(h_nl=0.6, d_nl=0.002, h_lin=0.62, d_lin=-0.001)
    u = 0.05
    d = sup.step(0.0, estimate(**e_kw, flow=u))
    applied = [d.u]
    assert (d.u, d.severity, d.solution.status) == (clip(plan[0], u), OK, "optimal")
    assert nmpc.calls[0] == (0.6, u, 0.002)  # the nonlinear design model's estimate
    for k in range(1, N):  # failures 1..N-1: the plan's remaining moves, each rate-limited from the applied input
        u_prev, u_plan = d.u, plan[k]
        d = sup.step(k * T_S, estimate(**e_kw, flow=u_prev))
        assert d.solution.status == "fallback: shifted previous plan" and d.severity == WARN
        assert d.u == clip(u_plan, u_prev), k
        assert sup.consecutive_failures == k
        applied.append(d.u)
    assert applied[3] == applied[2] + DQ_MAX < plan[3]  # the plan's jump, rate-limited
    # Failure N: the other controllers in MODES order, lmpc first, with the linear design model's estimate.
    u_prev = d.u
    d = sup.step(N * T_S, estimate(**e_kw, flow=u_prev))
    expected = LMPC(TANK, MPC).solve(0.62, u_prev, -0.001, np.full(N, 1.6))
    assert expected.success
    assert (d.solution.status, d.severity, d.solution.success) == ("fallback: lmpc", WARN, False)
    assert d.u == pytest.approx(expected.u, abs=1e-12)
    assert MPC.dq_min - TOL <= d.u - u_prev <= MPC.dq_max + TOL
    assert (sup.fallbacks, sup.consecutive_failures) == (N, N)
    # The next successful solve ends the chain.
    u_prev = d.u
    d = sup.step((N + 1) * T_S, estimate(**e_kw, flow=u_prev))
    assert (d.severity, d.u, sup.consecutive_failures, sup.fallbacks) == (OK, clip(0.03, u_prev), 0, N)


def test_failure_without_a_plan_goes_to_the_next_mode_with_its_own_estimate():
    sup = supervisor("nmpc", nmpc=Scripted(), lmpc=Scripted())  # neither has ever solved
    u = 0.05
    d = sup.step(0.0, estimate(0.7, 0.003, 0.71, 0.004, flow=u))
    expected = LTVMPC(TANK, MPC).solve(0.7, u, 0.003, np.full(N, 1.6))  # ltv: nonlinear design model
    assert expected.success
    assert (d.solution.status, d.severity) == ("fallback: ltv", WARN)
    assert d.u == pytest.approx(expected.u, abs=1e-12)
    assert sup.controllers["lmpc"].calls == [(0.71, u, 0.004)]
    assert sup.consecutive_failures == 1


def test_every_controller_failing_holds_the_input():
    # The real LMPC and LTV-MPC fail with one OSQP iteration; the NMPC never solves.
    sup = supervisor("nmpc", settings=MPC.replace(lmpc_max_iter=1), nmpc=Scripted())
    u = 0.05
    d = sup.step(0.0, estimate(0.4, flow=u))
    assert (d.solution.status, d.severity, d.solution.success) == ("fallback: hold previous input", WARN, False)
    assert d.u == u == d.u_prev  # the reference 1.6 m would need a larger flow
    for k in range(1, 3):
        d = sup.step(k * T_S, estimate(0.4, flow=u))
        assert (d.u, d.severity, d.solution.success) == (u, WARN, False)
    assert sup.fallbacks == 3


def test_a_controller_that_never_solved_has_no_plan_to_shift():
    """The chain's first link is the active controller's own previous plan. One that has
    never solved has none: every failure must go on to the next mode (here the real LMPC),
    not apply the base class's stored hold of an older input as a "shifted previous plan"."""
    sup = supervisor("nmpc", nmpc=Scripted())
    twin, r = LMPC(TANK, MPC), np.full(N, 1.6)  # the same solves as the supervisor's LMPC
    u = 0.05
    for k in range(3):
        d = sup.step(k * T_S, estimate(0.6, flow=u))
        expected = twin.solve(0.6, u, 0.0, r)
        assert (k, d.solution.status) == (k, "fallback: lmpc")
        assert d.u == pytest.approx(expected.u, abs=1e-12), k
        u = d.u


def test_new_settings_keep_the_plan_for_the_fallback_unless_the_horizon_changes():
    """configure() rebuilds the controllers; with the same N each continues its predecessor's
    plan, so a solver made to fail by the new settings still has the plan to shift."""
    sup = supervisor("lmpc")
    first = sup.step(0.0, estimate(0.6, 0.0, 0.6, 0.0, flow=0.05))
    assert first.solution.status == "optimal"
    plan = sup.controllers["lmpc"].plan.copy()
    sup.configure(MPC.replace(lmpc_max_iter=1))
    assert np.array_equal(sup.controllers["lmpc"].plan, plan)
    d = sup.step(T_S, estimate(0.6, 0.0, 0.6, 0.0, flow=first.u))
    assert d.solution.status == "fallback: shifted previous plan" and d.u == clip(plan[1], first.u)
    sup.configure(MPC.replace(N=N + 1, lmpc_max_iter=1))
    assert sup.controllers["lmpc"].plan is None


def test_stale_estimate_moves_rate_limited_to_the_flow_that_holds_the_reference():
    sup = supervisor("nmpc", reference=1.6)
    stale = estimate(0.5, d_nl=0.004, d_lin=-0.02, flow=0.05)
    target = TANK.k_v * math.sqrt(1.6) - 0.004  # the nonlinear model's d for the nmpc
    u_prev = 0.05
    for k in range(8):  # 0.06, 0.07, 0.08, 0.09, then the target
        d = sup.step(k * T_S, stale, age=TIMEOUT + 1e-6 + k * T_S)
        assert (d.severity, d.solution.status) == (ERROR, "safe input: estimate stale")
        # From the last published input, not the stale estimate's applied flow (after the first sample).
        assert d.u_prev == u_prev
        assert d.u == min(u_prev + DQ_MAX, target)
        u_prev = d.u
    assert u_prev == target
    # Age exactly estimate_timeout is not stale: the controller solves.
    assert sup.step(8 * T_S, estimate(0.5, flow=u_prev), age=TIMEOUT).severity == OK


def test_an_estimate_measured_before_the_last_input_is_rate_limited_from_that_input():
    """u_{-1} is the estimate's applied flow when its measurement came after the last
    published input (or its time is not known), else that input: an estimator that works
    through a backlog delivers estimates with an older applied flow, and a step from it
    broke the rate limit against the valve (0.08 -> 0.10 in the burst test)."""
    up = [Q_MAX] * N  # a controller that always wants the most: every move at the rate limit
    sup = supervisor("nmpc", nmpc=Scripted([up] * 6))
    d = sup.step(0.0, estimate(0.6, flow=0.08), measured_at=-0.001)
    assert (d.u_prev, d.u) == (0.08, clip(Q_MAX, 0.08))
    last = d.u
    # measured before the last input's sample (at t = 0): its applied flow 0.07 is older than it
    d = sup.step(T_S, estimate(0.6, flow=0.07), measured_at=0.0)
    assert (d.u_prev, d.u) == (last, clip(Q_MAX, last))
    # measured after it: its applied flow is what the valve did since (here not the input)
    d = sup.step(2 * T_S, estimate(0.6, flow=0.05), measured_at=T_S + 0.001)
    assert (d.u_prev, d.u) == (0.05, clip(Q_MAX, 0.05))
    # no measurement time (the offline loop): the applied flow
    d = sup.step(3 * T_S, estimate(0.6, flow=0.04))
    assert (d.u_prev, d.u) == (0.04, clip(Q_MAX, 0.04))
    assert all(c[1] == u for c, u in zip(sup.controllers["nmpc"].calls, (0.08, last, 0.05, 0.04)))


def test_resume_starts_from_the_applied_flow_and_forgets_the_plan_of_before():
    """After a pause (the controller node deactivated, then activated) the first input steps
    from the applied flow the estimate reports, also when that estimate's measurement time is
    not after the last input of before the pause (which would otherwise count as a lagging
    estimate: u_{-1} the old input); and a failed solve does not fall back on the plan of before."""
    up = [Q_MAX] * N
    sup = supervisor("nmpc", nmpc=Scripted([up, up, None]))
    d = sup.step(10.0, estimate(0.6, flow=0.08), measured_at=9.9)
    assert d.u == clip(Q_MAX, 0.08)
    sup.resume()  # meanwhile the valve went to its fail-safe flow, 0
    d = sup.step(10.0 + T_S, estimate(0.6, flow=0.0), measured_at=10.0)
    assert (d.u_prev, d.u) == (0.0, clip(Q_MAX, 0.0))
    sup.resume()
    d = sup.step(10.0 + 2 * T_S, estimate(0.6, flow=0.0), measured_at=10.0 + T_S)
    assert not d.solution.status.startswith("fallback: shifted"), d.solution.status


def test_stale_estimate_going_down_stops_at_the_input_bound():
    sup = supervisor("lmpc", reference=0.1)
    target = TANK.k_v * math.sqrt(0.1) - 0.05  # < q_min: the linear model's d for the lmpc
    assert target < Q_MIN
    u = 0.035
    for k in range(5):
        d = sup.step(k * T_S, estimate(0.5, d_nl=0.0, d_lin=0.05, flow=0.035), age=2 * TIMEOUT)
        assert d.u == max(u + MPC.dq_min, Q_MIN) and d.severity == ERROR
        u = d.u
    assert u == Q_MIN


def test_no_estimate_holds_the_input_no_reference_holds_it_with_a_warning():
    sup = supervisor("nmpc", reference=None)
    d = sup.step(0.0, None)  # nothing published yet: the steady-state flow of h_L
    assert (d.u, d.severity, d.solution.status) == (steady_flow(TANK.h_L), ERROR, "safe input: no estimate")
    assert math.isnan(d.level_estimate) and math.isnan(d.reference)
    d = sup.step(T_S, estimate(0.8, flow=0.07))  # no reference: hold the applied flow
    assert (d.u, d.severity, d.solution.status) == (0.07, WARN, "safe input: no reference: holding the input")
    sup.set_reference(ReferenceProfile.constant(1.6))
    d = sup.step(2 * T_S, None)
    assert (d.u, d.severity, d.reference) == (0.07, ERROR, 1.6)


def test_mode_switch_is_bumpless():
    sup = supervisor("lmpc", reference=1.6)
    u = steady_flow(0.4)
    for k in range(2):
        u = sup.step(k * T_S, estimate(0.4, flow=u)).u
    assert sup.switch("nmpc") == "switched lmpc -> nmpc"
    u = sup.step(2 * T_S, estimate(0.45, 0.001, 0.44, 0.002, flow=u)).u
    assert sup.switch("lmpc") == "switched nmpc -> lmpc" and sup.switch("lmpc") == ""
    with pytest.raises(ValueError, match="mode must be one of"):
        sup.switch("pid")
    assert sup.mode == "lmpc"
    d = sup.step(3 * T_S, estimate(0.47, 0.001, 0.46, 0.002, flow=u))
    cold = LMPC(TANK, MPC).solve(0.46, u, 0.002, np.full(N, 1.6))  # a fresh controller from the applied input
    assert d.severity == OK and d.u_prev == u
    assert d.u == pytest.approx(cold.u, abs=1e-12)
    assert d.u == pytest.approx(u + DQ_MAX, abs=MPC.lmpc_tol)  # far below 1.6 m: at the rate limit, not beyond
    assert d.u - u <= MPC.dq_max + TOL


def test_switch_starts_the_new_controller_cold():
    plan = [0.05] * N
    sup = supervisor("lmpc", lmpc=Scripted([plan]))  # its one solve succeeds, every later one fails
    assert sup.step(0.0, estimate(0.5, flow=0.05)).severity == OK
    sup.switch("nmpc")
    u = sup.step(T_S, estimate(0.5, flow=0.05)).u
    sup.switch("lmpc")
    d = sup.step(2 * T_S, estimate(0.5, flow=u))
    # Its plan from before the switch is forgotten: nothing to shift, on to the next mode.
    assert (d.solution.status, d.severity) == ("fallback: nmpc", WARN)
    assert MPC.dq_min - TOL <= d.u - u <= MPC.dq_max + TOL
    assert sup.consecutive_failures == 1
    sup.switch("nmpc")
    assert sup.consecutive_failures == 0


def test_set_reference_clips_into_the_level_bounds():
    sup = supervisor("nmpc", reference=None)
    inside = ReferenceProfile([0.0, 10.0], [MPC.h_min, MPC.h_max])
    assert sup.set_reference(inside) == "" and sup.reference is inside
    text = sup.set_reference(ReferenceProfile([0.0, 4.0, 8.0], [MPC.h_max + 0.5, 1.0, MPC.h_min - 0.3]))
    assert text == f"reference received, clipped into the level bounds [{MPC.h_min}, {MPC.h_max}] m"
    assert sup.reference.times == [0.0, 4.0, 8.0]
    assert sup.reference.levels == [MPC.h_max, 1.0, MPC.h_min]
    assert sup.step(0.0, estimate(1.0, flow=0.05)).reference == MPC.h_max


# -- the controller's sample schedule on wall time -------------------------------------------
WAIT = 0.5  # estimate_wait [s]


def test_wall_schedule_solves_each_estimate_once_in_phase_with_its_arrival():
    schedule = WallSampleSchedule(T_S, WAIT)
    assert schedule.on_estimate(100.0) and schedule.sample == 0
    assert schedule.deadline() == 100.0 + T_S + WAIT
    assert schedule.on_estimate(100.0 + T_S + 0.03) and schedule.sample == 1  # a late estimate re-phases
    assert schedule.phase == pytest.approx(100.03, abs=1e-12)
    assert not schedule.on_estimate(100.0 + T_S + 0.05)  # a second estimate of sample 1: not solved, re-phases
    assert schedule.deadline() == pytest.approx(100.05 + 2 * T_S + WAIT, abs=1e-12)


def test_wall_schedule_deadline_solves_the_sample_due_now():
    schedule = WallSampleSchedule(T_S, WAIT)
    schedule.on_estimate(0.0)
    schedule.on_deadline(T_S + WAIT)  # sample 1's estimate did not come
    assert schedule.sample == 1 and schedule.deadline() == 2 * T_S + WAIT
    schedule.on_deadline(5 * T_S + WAIT + 0.2)  # a stall of the process: the present sample, not each one missed
    assert schedule.sample == 5
    assert not schedule.on_estimate(5 * T_S + 0.01)  # sample 5 was solved at its deadline
    assert schedule.on_estimate(6 * T_S)


def test_wall_schedule_follows_a_new_estimate_wait_and_needs_an_estimate_first():
    schedule = WallSampleSchedule(T_S, WAIT)
    with pytest.raises(ValueError, match="before the first estimate"):
        schedule.deadline()
    schedule.on_estimate(0.0)
    schedule.estimate_wait = 0.1
    assert schedule.deadline() == T_S + 0.1
    with pytest.raises(ValueError, match="sample time must be > 0"):
        WallSampleSchedule(0.0, WAIT)


# -- the estimator's sample pairing ----------------------------------------------------------

def pairing(margin=0.0):
    return SamplePairing(TANK, make_estimators(TANK, TUNING, "ekf"), margin)


class Manual:
    """The same filters driven by hand in the order the pairing must use."""

    def __init__(self):
        self.filters = make_estimators(TANK, TUNING, "ekf")

    def start(self, y, flow):
        for f in self.filters.values():
            f.correct(y, applied_flow=flow)

    def propagate(self, *flows):
        for u in flows:
            for f in self.filters.values():
                f.propagate(u)

    def correct(self, y):
        for f in self.filters.values():
            f.correct(y)

    def assert_same(self, est, flow):
        assert est is not None and est.applied_flow == flow
        assert est.level == {m: f.level for m, f in self.filters.items()}
        assert est.disturbance == {m: f.disturbance for m, f in self.filters.items()}


FLOWS, LEVELS = [0.04, 0.06, 0.055], [0.5, 0.52, 0.55]


@pytest.mark.parametrize("level_first", [False, True])
def test_level_pairs_with_its_flow_in_either_order(level_first):
    p, m = pairing(), Manual()
    for k, (q, y) in enumerate(zip(FLOWS, LEVELS)):
        m.start(y, q) if k == 0 else (m.propagate(q), m.correct(y))
        first, second = (p.level(y), p.applied_flow(q)) if level_first else (p.applied_flow(q), p.level(y))
        assert first.estimate is None and first.problem == "" and second.problem == ""
        m.assert_same(second.estimate, q)
        if k == 0:  # started at a steady state of the Euler model under the flow before it
            assert second.estimate.level["nonlinear"] == y
            assert second.estimate.disturbance["nonlinear"] == pytest.approx(steady_flow(y) - q, abs=1e-15)
    assert (p.measurements, p.predicted_samples, p.superseded_measurements) == (3, 0, 0)


def test_impossible_values_are_rejected_counted_and_not_used():
    p = pairing()
    bad_levels = [math.nan, math.inf, -math.inf, -1e-6, H_MAX + 1e-6, None, "abc"]
    bad_flows = [math.nan, math.inf, Q_MIN - 1e-6, Q_MAX + 1e-6, None, "abc"]
    for y in bad_levels:
        r = p.level(y)
        assert r.estimate is None and "rejected measured level" in r.problem
    for q in bad_flows:
        r = p.applied_flow(q)
        assert r.estimate is None and "rejected applied inlet flow" in r.problem
    assert (p.rejected_measurements, p.rejected_flows, p.measurements) == (len(bad_levels), len(bad_flows), 0)
    assert p.level(0.5).estimate is None  # no rejected flow is pending: the level waits
    m = Manual()
    m.start(0.5, Q_MAX + FLOW_TOLERANCE / 2)
    m.assert_same(p.applied_flow(Q_MAX + FLOW_TOLERANCE / 2).estimate, Q_MAX + FLOW_TOLERANCE / 2)
    wide = pairing(margin=0.05)  # measurement_margin widens [0, h_max] on both sides, no more
    assert [bool(wide.level(y).problem.startswith("rejected")) for y in (H_MAX + 0.1, -0.05, H_MAX + 0.05)] \
        == [True, False, False]
    assert (wide.rejected_measurements, wide.superseded_measurements) == (1, 1)


def test_burst_of_levels_keeps_only_the_newest():
    p, m = pairing(), Manual()
    p.applied_flow(FLOWS[0])
    p.level(LEVELS[0])
    m.start(LEVELS[0], FLOWS[0])
    burst = [0.51, 0.53, 0.52]
    results = [p.level(y) for y in burst]
    assert [r.problem != "" for r in results] == [False, True, True]
    assert all(r.estimate is None for r in results)
    m.propagate(FLOWS[1])
    m.correct(burst[-1])
    m.assert_same(p.applied_flow(FLOWS[1]).estimate, FLOWS[1])
    assert (p.superseded_measurements, p.measurements) == (2, 2)


def test_samples_without_a_usable_level_are_predicted_with_their_flow():
    p, m = pairing(), Manual()
    p.applied_flow(0.03)  # before the first level: nothing to predict through
    assert p.level(math.nan).problem and p.predicted_samples == 0 and p.estimate().applied_flow == 0.03
    assert p.level(0.5).estimate is None  # waits for its own sample's flow
    m.start(0.5, 0.035)
    m.assert_same(p.applied_flow(0.035).estimate, 0.035)
    p.applied_flow(0.04)  # its level is missing ...
    assert p.applied_flow(0.045).estimate is None and p.predicted_samples == 1  # ... predicted through
    m.propagate(0.04, 0.045)
    m.correct(0.49)
    m.assert_same(p.level(0.49).estimate, 0.045)
    p.applied_flow(0.05)
    assert p.level(-1.0).estimate is None and p.predicted_samples == 2  # rejected: predicted at once
    m.propagate(0.05)
    m.assert_same(p.estimate(), 0.05)
    p.applied_flow(0.055)
    m.propagate(0.055)
    m.correct(0.48)
    m.assert_same(p.level(0.48).estimate, 0.055)
    assert (p.measurements, p.rejected_measurements, p.predicted_samples) == (3, 2, 2)


def started(m=None):
    p = pairing()
    p.applied_flow(FLOWS[0])
    p.level(LEVELS[0], now=0.0)
    if m is not None:
        m.start(LEVELS[0], FLOWS[0])
    return p


def test_expire_uses_a_waiting_level_on_its_second_call_past_the_wait():
    m = Manual()
    p = started(m)
    assert p.expire(200.0, WAIT).estimate is None  # nothing waits
    assert p.level(0.6, now=100.0).estimate is None
    assert p.expire(100.0 + 0.99 * WAIT, WAIT).estimate is None and not p.overdue
    assert p.expire(100.0 + WAIT, WAIT).estimate is None and p.overdue  # the first call only marks it
    m.propagate(FLOWS[0])  # the last known flow
    m.correct(0.6)
    m.assert_same(p.expire(100.0 + WAIT + 0.01, WAIT).estimate, FLOWS[0])
    assert p.measurements == 2 and p.waiting is None
    assert p.expire(100.0 + 2 * WAIT, WAIT).estimate is None


def test_flow_between_the_two_expire_calls_pairs_normally():
    m = Manual()
    p = started(m)
    p.level(0.6, now=100.0)
    assert p.expire(100.0 + WAIT, WAIT).estimate is None
    m.propagate(FLOWS[1])
    m.correct(0.6)
    m.assert_same(p.applied_flow(FLOWS[1]).estimate, FLOWS[1])
    assert p.expire(100.0 + 2 * WAIT, WAIT).estimate is None
    assert (p.measurements, p.predicted_samples) == (2, 0)


def test_a_newer_level_restarts_the_wait_and_the_overdue_mark():
    m = Manual()
    p = started(m)
    p.level(0.6, now=100.0)
    p.expire(100.0 + WAIT, WAIT)  # marks 0.6 overdue
    p.level(0.61, now=100.0 + WAIT + 0.1)  # supersedes it
    assert p.expire(100.0 + WAIT + 0.2, WAIT).estimate is None
    assert p.expire(100.0 + 2 * WAIT + 0.1, WAIT).estimate is None  # first call past the newer level's wait
    m.propagate(FLOWS[0])
    m.correct(0.61)
    m.assert_same(p.expire(100.0 + 2 * WAIT + 0.2, WAIT).estimate, FLOWS[0])


# -- the plant's valve -----------------------------------------------------------------------

H0 = 0.4


def plant(valve=VALVE):
    return PlantProcess(TANK, H0, valve)


def test_valve_applies_commands_clipped_from_their_time_and_closes_without_any():
    p = plant()
    assert VALVE.initial_flow is None and p.flow == steady_flow(H0)
    assert plant(dataclasses.replace(VALVE, initial_flow=0.03)).flow == 0.03
    assert p.command(0.07, 0.5) is None and p.flow == 0.07
    # The valve has no rate limit: the mean over the sample is the volume over the time.
    assert p.sample(T_S).applied_flow == pytest.approx((steady_flow(H0) * 0.5 + 0.07 * (T_S - 0.5)) / T_S, rel=1e-12)
    assert p.sample(2 * T_S).applied_flow == 0.07  # constant over the sample: exactly the flow
    assert "clipped" in p.command(Q_MAX + 0.5, 2 * T_S) and p.flow == Q_MAX
    assert "clipped" in p.command(Q_MIN - 0.5, 2 * T_S + 1.0) and p.flow == Q_MIN
    assert p.sample(3 * T_S).applied_flow == pytest.approx((Q_MAX * 1.0 + Q_MIN * (T_S - 1.0)) / T_S, rel=1e-12)
    assert (p.commands_applied, p.commands_clamped, p.commands_ignored) == (3, 2, 0)
    idle = plant()  # no command at all: the fail-safe at t0 + command_timeout
    idle.advance_to(VALVE.command_timeout - 1e-6)
    assert not idle.failsafe_active and idle.flow == steady_flow(H0)
    idle.advance_to(VALVE.command_timeout)
    assert idle.failsafe_active and idle.flow == VALVE.failsafe_flow


def test_failsafe_after_the_command_timeout_and_release_on_the_next_valid_command():
    valve = dataclasses.replace(VALVE, failsafe_flow=0.02)  # within [q_min, q_max], distinguishable from 0
    timeout = valve.command_timeout
    p = plant(valve)
    p.command(0.06, 1.0)
    deadline = 1.0 + timeout
    p.sample(deadline - 1.0)
    p.advance_to(deadline - 1e-6)
    assert not p.failsafe_active and p.flow == 0.06
    p.advance_to(deadline)
    assert p.failsafe_active and p.flow == 0.02
    # At exactly the deadline: the sample over [deadline - 1, deadline + 1] sees half of each flow.
    assert p.sample(deadline + 1.0).applied_flow == pytest.approx((0.06 + 0.02) / 2, rel=1e-12)
    assert p.command(math.nan, deadline + 2.0) is not None and p.failsafe_active  # not a valid command
    p.command(0.05, deadline + 3.0)
    assert not p.failsafe_active and p.flow == 0.05
    p.advance_to(deadline + 3.0 + timeout - 1e-6)
    assert not p.failsafe_active  # the timeout restarts at the release
    p.advance_to(deadline + 3.0 + timeout)
    assert p.failsafe_active and p.flow == 0.02


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None, "0.05"])
def test_non_finite_commands_are_ignored_and_change_nothing(bad):
    p = plant()
    p.command(0.06, 1.0)
    before = (p.flow, p.last_command_time, p.commands_applied, p.commands_clamped)
    assert "ignored" in p.command(bad, 2.0)
    assert (p.flow, p.last_command_time, p.commands_applied, p.commands_clamped) == before
    assert p.commands_ignored == 1
    assert p.sample(T_S).applied_flow == pytest.approx((steady_flow(H0) + 0.06) / 2, rel=1e-12)
    p.advance_to(1.0 + VALVE.command_timeout)  # an ignored command does not postpone the fail-safe
    assert p.failsafe_active


# -- FirstDelivery: one reference topic on two subscriptions -------------------------------------

def _info(stamp: int, sequence: int) -> dict:
    return {"source_timestamp": stamp, "publication_sequence_number": sequence}


def test_first_delivery_takes_each_message_once():
    once = FirstDelivery()
    assert [once.first(_info(100, 1)), once.first(_info(100, 1)), once.first(_info(200, 2)),
            once.first(_info(200, 2))] == [True, False, True, False]


def test_first_delivery_never_takes_a_message_published_before_the_newest_taken():
    """A depth-1 latched writer replaced message 1 by message 2 before the volatile reader got
    it: that reader delivers 2 first, the latched reader then 1 and 2. Only 2 is taken, so the
    later reference stays in force (as measured in the references test: 1 arrived 52 ms after 2)."""
    once = FirstDelivery()
    assert once.first(_info(200, 2)) is True
    assert once.first(_info(100, 1)) is False
    assert once.first(_info(200, 2)) is False
    assert once.first(_info(300, 1)) is True  # another publisher's newer message
