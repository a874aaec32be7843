"""Core: the piecewise-constant reference and its preview r_k = r(t + k*T_s)."""
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tank_mpc.reference import MAX_TRAJECTORY_POINTS, ReferenceProfile, trajectory_profile

PAPER = ReferenceProfile([0.0, 50.0, 300.0], [0.4, 1.6, 0.4])


@pytest.mark.parametrize('t,expected', [
    (-10.0, 0.4),  # before the first point: the first value
    (0.0, 0.4), (49.0, 0.4), (49.999, 0.4),
    (50.0, 1.6), (51.0, 1.6), (299.999, 1.6),
    (300.0, 0.4), (400.0, 0.4), (1e6, 0.4),  # holds the last breakpoint
])
def test_value_is_piecewise_constant(t, expected):
    assert PAPER.value(t) == expected


def test_last_breakpoint_held():
    r = ReferenceProfile([0.0, 10.0], [0.5, 1.2])
    assert r.value(10.0) == 1.2
    assert r.value(1e9) == 1.2
    assert np.array_equal(r.preview(100.0, 10, 2.0), np.full(10, 1.2))


def test_preview_sees_the_step_nine_samples_ahead():
    N, T_s = 10, 2.0
    # At t = 30 s the preview (30..48 s) does not reach the step at 50 s...
    assert np.array_equal(PAPER.preview(30.0, N, T_s), np.full(N, 0.4))
    # ...at t = 32 s (k = 16) its last element r_9 = r(50) does.
    assert np.array_equal(PAPER.preview(32.0, N, T_s), np.array([0.4] * 9 + [1.6]))
    assert np.array_equal(PAPER.preview(34.0, N, T_s), np.array([0.4] * 8 + [1.6] * 2))
    assert np.array_equal(PAPER.preview(50.0, N, T_s), np.full(N, 1.6))
    # Step down at 300 s first seen at t = 282 s (k = 141).
    assert np.array_equal(PAPER.preview(280.0, N, T_s), np.full(N, 1.6))
    assert np.array_equal(PAPER.preview(282.0, N, T_s), np.array([1.6] * 9 + [0.4]))


def test_preview_with_sample_times_as_computed_in_the_loop():
    """k*T_s + j*T_s with floats lands exactly on the breakpoints."""
    for k in range(200):
        t = k * 2.0
        preview = PAPER.preview(t, 10, 2.0)
        expected = [0.4 if (tt < 50.0 or tt >= 300.0) else 1.6 for tt in (t + 2.0 * j for j in range(10))]
        assert preview.tolist() == expected, k


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(
    times=st.lists(st.floats(0.0, 500.0, allow_nan=False), min_size=1, max_size=6, unique=True)
    .map(sorted).filter(lambda ts: all(b - a > 1e-6 for a, b in zip(ts, ts[1:]))),
    data=st.data(),
    t=st.floats(-50.0, 600.0, allow_nan=False),
    N=st.integers(1, 30),
    T_s=st.floats(0.1, 10.0, allow_nan=False),
)
def test_preview_property(times, data, t, N, T_s):
    levels = data.draw(st.lists(st.floats(0.0, 2.0, allow_nan=False), min_size=len(times), max_size=len(times)))
    r = ReferenceProfile(times, levels)
    preview = r.preview(t, N, T_s)
    assert preview.shape == (N,)
    for k in range(N):
        tk = t + k * T_s
        assert preview[k] == r.value(tk)
        # The value is that of the last breakpoint at or before tk (the first before all).
        before = [lv for tb, lv in zip(times, levels) if tb <= tk]
        expected = before[-1] if before else levels[0]
        if all(abs(tk - tb) > 1e-6 for tb in times):  # away from the tie-breaking resolution
            assert preview[k] == expected


@pytest.mark.parametrize('times,levels', [
    ([0.0, 50.0, 30.0], [0.4, 1.6, 0.4]),  # unsorted
    ([50.0, 0.0], [1.6, 0.4]),
    ([0.0, 50.0, 50.0], [0.4, 1.6, 0.4]),  # duplicate
    ([0.0, 0.0], [0.4, 0.4]),
])
def test_unsorted_or_duplicate_times_rejected(times, levels):
    with pytest.raises(ValueError, match='strictly increasing'):
        ReferenceProfile(times, levels)


@pytest.mark.parametrize('times,levels', [
    ([], []),
    ([0.0, 1.0], [0.4]),
    ([0.0], [0.4, 0.5]),
])
def test_length_mismatch_rejected(times, levels):
    with pytest.raises(ValueError, match='as many times as levels'):
        ReferenceProfile(times, levels)


@pytest.mark.parametrize('times,levels', [
    ([0.0, math.nan], [0.4, 0.5]),
    ([0.0], [math.inf]),
])
def test_non_finite_rejected(times, levels):
    with pytest.raises(ValueError, match='finite'):
        ReferenceProfile(times, levels)


def test_constant_and_clipped():
    assert np.array_equal(ReferenceProfile.constant(0.8).preview(123.0, 5, 2.0), np.full(5, 0.8))
    clipped = ReferenceProfile([0.0, 10.0], [-1.0, 3.0]).clipped(0.0, 2.0)
    assert clipped.levels == [0.0, 2.0] and clipped.times == [0.0, 10.0]


# -- a trajectory message's points -> profile (tank_mpc.reference.trajectory_profile) --------
def test_trajectory_profile_times_from_the_base():
    profile = trajectory_profile(100.0, [(0.0, [1.2]), (120.0, [0.6, 9.9])])
    assert profile.times == [100.0, 220.0] and profile.levels == [1.2, 0.6]


@pytest.mark.parametrize('points,reason', [
    ([], "it has no points"),
    ([(0.0, [])], "a point without a finite positions[0] (level)"),
    ([(0.0, [math.nan])], "a point without a finite positions[0] (level)"),
    ([(0.0, [1.0]), (10.0, [math.inf])], "a point without a finite positions[0] (level)"),
    ([(10.0, [1.0]), (10.0, [0.5])], "strictly increasing"),
    ([(float(i), [1.0]) for i in range(MAX_TRAJECTORY_POINTS + 1)], f"more than {MAX_TRAJECTORY_POINTS}"),
])
def test_trajectory_profile_refuses_with_the_reason(points, reason):
    with pytest.raises(ValueError, match=re.escape(reason)):
        trajectory_profile(0.0, points)


def test_trajectory_profile_takes_the_largest_allowed():
    points = [(float(i), [0.5]) for i in range(MAX_TRAJECTORY_POINTS)]
    assert len(trajectory_profile(0.0, points).times) == MAX_TRAJECTORY_POINTS
