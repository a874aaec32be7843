"""The fleet's window waits until the fleet has settled (``fleet.settled``): every tank's
last SETTLE_SAMPLES samples whose deadline has passed on time. At K = 700 the children
were still working off their start-up for 7 s after the last tank's first flow, and the
window's first 16 s held its misses. Pure: the watcher's records as lists of times."""
from __future__ import annotations

from tank_bringup_scripts.fleet import DEADLINE_FRACTION, SETTLE_SAMPLES, TankTiming, settled

T_S = 2.0


def _tank(late: set[int], absent: set[int] = frozenset(), samples: int = 12) -> TankTiming:
    """Levels at k*T_s (those of ``absent`` never came), each flow 10 ms after its level, those
    of ``late`` 1.5 s after it."""
    levels = [k * T_S for k in range(samples) if k not in absent]
    flows = [k * T_S + (1.5 if k in late else 0.01) for k in range(samples) if k not in absent]
    return TankTiming(levels, flows)


def _now_after(sample: int) -> float:
    """The time at which the deadline of ``sample`` has just passed."""
    return sample * T_S + DEADLINE_FRACTION * T_S + 0.01


def test_settled_once_every_tank_is_on_time_for_long_enough():
    tanks = [_tank(late={0, 1, 2}), _tank(late=set())]
    assert not settled(tanks, _now_after(2), T_S)  # the first tank's last samples were late
    assert not settled(tanks, _now_after(2 + SETTLE_SAMPLES - 1), T_S)  # one of them still in the span
    assert settled(tanks, _now_after(2 + SETTLE_SAMPLES), T_S)


def test_a_level_that_never_came_is_not_settled():
    tanks = [_tank(late=set(), absent={6}), _tank(late=set())]
    assert settled(tanks, _now_after(5), T_S)
    assert not settled(tanks, _now_after(7), T_S)
    assert settled(tanks, _now_after(6 + SETTLE_SAMPLES + 1), T_S)


def test_a_tank_that_stopped_is_not_settled():
    tanks = [_tank(late=set(), samples=5), _tank(late=set())]
    assert not settled(tanks, _now_after(8), T_S)
