"""The live view's forwarding schedule on wall time (tank_bringup_scripts.live_forwarding): a
tank's messages are due DELAY s after its flow, a tank without flows after IDLE_SAMPLES sample
times, and nothing is due in between."""
from __future__ import annotations

import pytest

from tank_bringup_scripts.live_forwarding import DELAY, IDLE_SAMPLES, ForwardSchedule

T_S = 0.1


def test_a_tank_is_due_delay_after_its_flow_and_not_before():
    schedule = ForwardSchedule(["/a", "/b"], T_S, now=0.0)
    schedule.flow("/a", 0.003)
    assert schedule.next_time() == pytest.approx(0.003 + DELAY)
    assert schedule.due(0.003 + DELAY / 2) == []
    schedule.flow("/a", 0.004)  # a second flow does not push the due time back
    assert schedule.due(0.003 + DELAY) == ["/a"]
    assert schedule.due(0.003 + DELAY) == []  # forwarded: due again only after its next flow or when idle


def test_a_tank_without_flows_is_due_after_idle_samples():
    schedule = ForwardSchedule(["/a", "/b"], T_S, now=0.0)
    idle = IDLE_SAMPLES * T_S + DELAY
    schedule.flow("/a", 0.05)
    assert schedule.due(0.05 + DELAY) == ["/a"]
    assert schedule.next_time() == pytest.approx(idle)  # /b's, since it started
    assert schedule.due(idle - 1e-6) == []
    assert schedule.due(idle) == ["/b"]
    assert schedule.next_time() == pytest.approx(0.05 + DELAY + idle)  # /a's, idle since its forwarding


@pytest.mark.parametrize("sample_time, delay", [(0.0, DELAY), (float("nan"), DELAY), (T_S, -0.01)])
def test_a_bad_schedule_is_refused(sample_time, delay):
    with pytest.raises(ValueError, match="sample_time"):
        ForwardSchedule(["/a"], sample_time, now=0.0, delay=delay)
