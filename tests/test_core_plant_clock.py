"""Core: the plant's clock server in its three modes (tank_plant.clock, no rclpy): which
sample is due on each timer, command and start request, and what the node is to publish."""
import pytest

from tank_plant.clock import CLOCK_REPEAT, NS, Action, ClockServer, to_ns

CLOCK, SAMPLE, AWAIT, LATE, FINISH = Action.CLOCK, Action.SAMPLE, Action.AWAIT, Action.LATE, Action.FINISH
T_S = 2.0


def test_realtime_sample_of_the_wall_clock_a_late_timer_shifts_nothing():
    clock = ClockServer("realtime", T_S)
    assert clock.running and not clock.may_start()
    assert clock.begin_realtime(100.0) == [SAMPLE] and clock.k == 0 and clock.t == 0.0
    assert clock.on_realtime_timer(100.0 + 0.9 * T_S) == [SAMPLE] and clock.k == 1 and clock.t == T_S
    assert clock.on_realtime_timer(100.0 + 1.2 * T_S) == []  # still sample 1
    assert clock.on_realtime_timer(100.0 + 3.4 * T_S) == [SAMPLE] and clock.k == 3  # 2 skipped, not shifted
    assert clock.on_realtime_timer(100.0 + 4.0 * T_S) == [SAMPLE] and clock.sim_ns == 4 * to_ns(T_S)
    assert clock.command_time(100.0 + 4.25 * T_S) == pytest.approx(4.25 * T_S)
    assert clock.start(101.0) is None  # realtime runs from its start on


def test_realtime_finishes_once_at_the_stop_time():
    clock = ClockServer("realtime", T_S, stop_time=3 * T_S)
    clock.begin_realtime(0.0)
    assert [clock.on_realtime_timer(k * T_S) for k in (1, 2, 3, 4)] == [[SAMPLE], [SAMPLE], [FINISH], []]
    assert clock.finished and not clock.running


def test_accelerated_steps_of_clock_step_capped_at_the_sample():
    clock = ClockServer("accelerated", 1.0, clock_step=0.3)
    assert not clock.running and clock.may_start()
    assert clock.on_accelerated_timer() == []  # paused until started
    assert clock.start(5.0) == [CLOCK, SAMPLE] and clock.start(5.1) is None
    assert not clock.may_start()
    ticks = [clock.on_accelerated_timer() for _ in range(4)]
    assert ticks == [[CLOCK], [CLOCK], [CLOCK], [CLOCK, SAMPLE]]
    assert clock.k == 1 and clock.sim_ns == NS  # 0.3, 0.6, 0.9, then 1.0 exactly
    assert clock.on_command(6.0) == [] and clock.on_watchdog(60.0) == []  # lockstep only


def test_accelerated_stops_without_publishing_the_stop_sample():
    clock = ClockServer("accelerated", 1.0, stop_time=2.0, clock_step=0.5)
    clock.start(0.0)
    ticks = [clock.on_accelerated_timer() for _ in range(5)]
    assert ticks == [[CLOCK], [CLOCK, SAMPLE], [CLOCK], [CLOCK, FINISH], []]
    assert clock.finished and not clock.running and clock.start(1.0) is None and not clock.may_start()


def test_lockstep_each_command_begins_the_next_sample():
    clock = ClockServer("lockstep", T_S, step_timeout=1.0)
    assert clock.on_command(0.5) == [] and clock.on_watchdog(0.5) == []  # not started: nothing advances
    assert clock.start(10.0) == [CLOCK, SAMPLE, AWAIT] and clock.k == 0 and clock.waiting_since == 10.0
    for k in range(1, 1001):
        assert clock.on_command(10.0 + k * 1e-3) == [CLOCK, SAMPLE, AWAIT] and clock.k == k
    assert clock.sim_ns == 1000 * to_ns(T_S) and clock.t == 1000 * T_S
    assert clock.command_time(99.0) == clock.t  # sim time: the present sample's


def test_lockstep_watchdog_repeats_the_clock_then_goes_on_without_the_command():
    clock = ClockServer("lockstep", T_S, step_timeout=0.3)
    clock.start(10.0)
    assert clock.on_watchdog(10.0 + CLOCK_REPEAT / 2) == []
    assert clock.on_watchdog(10.0 + CLOCK_REPEAT * 1.2) == [CLOCK] and clock.clock_sent == 10.0 + CLOCK_REPEAT * 1.2
    assert clock.on_watchdog(10.0 + CLOCK_REPEAT * 1.5) == []  # repeated from the last /clock on
    assert clock.on_watchdog(10.3) == [LATE, CLOCK, SAMPLE, AWAIT] and clock.k == 1 and clock.waiting_since == 10.3
    assert clock.on_command(10.31) == [CLOCK, SAMPLE, AWAIT] and clock.k == 2


def test_lockstep_watchdog_period_follows_the_step_timeout():
    clock = ClockServer("lockstep", T_S, step_timeout=1.0)
    assert clock.watchdog_period == CLOCK_REPEAT
    clock.step_timeout = CLOCK_REPEAT / 5
    assert clock.watchdog_period == CLOCK_REPEAT / 5
    clock.start(0.0)
    assert clock.on_watchdog(CLOCK_REPEAT / 5) == [LATE, CLOCK, SAMPLE, AWAIT]


def test_lockstep_finishes_after_the_command_of_the_last_sample():
    clock = ClockServer("lockstep", T_S, stop_time=3 * T_S)
    clock.start(0.0)
    assert [clock.on_command(0.1 * k) for k in (1, 2, 3)] == [[CLOCK, SAMPLE, AWAIT]] * 2 + [[FINISH]]
    assert clock.finished and not clock.running and clock.k == 3
    assert clock.on_command(1.0) == [] and clock.on_watchdog(9.0) == [] and clock.start(9.0) is None


def test_without_autostart_only_a_start_request_starts():
    clock = ClockServer("lockstep", T_S, autostart=False)
    assert not clock.may_start()
    assert clock.start(0.0) == [CLOCK, SAMPLE, AWAIT]


@pytest.mark.parametrize("seconds", [0.1, 0.2, 2.0, 1e-3, 123.456])
def test_sim_time_converted_as_rclpy_converts(seconds):
    assert to_ns(seconds) == int(seconds * 1_000_000_000)
    clock = ClockServer("lockstep", seconds, stop_time=seconds * 7)
    assert clock.sample_ns == to_ns(seconds) and clock.stop_ns == to_ns(seconds * 7)


def test_bad_mode_and_sample_time_rejected():
    with pytest.raises(ValueError, match="clock_mode must be one of realtime, accelerated, lockstep, got 'fast'"):
        ClockServer("fast", T_S)
    with pytest.raises(ValueError, match="sample time must be > 0 s"):
        ClockServer("lockstep", 0.0)
