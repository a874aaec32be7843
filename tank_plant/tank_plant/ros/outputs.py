"""Optional outputs are built only for someone: a node's monitoring outputs (true_level,
level_estimate, disturbance_estimate, predicted_level, /diagnostics) are volatile, so a
publication while no subscription is matched reaches no one, now or later. Skipping it
changes nothing a subscriber can see and saves its CPU, which is most of a tank-sample's
in a fleet, where no one subscribes to them (docs/fleet.md, "Cost per tank-sample").

The loop's own topics (level, applied_inlet_flow, state_estimate, inlet_flow) are always
published: their subscribers are the loop itself.
"""
from __future__ import annotations

from rclpy.publisher import Publisher


def listened(publisher: Publisher) -> bool:
    """A subscription is matched with ``publisher`` (what it publishes now reaches someone)."""
    return publisher.get_subscription_count() > 0
