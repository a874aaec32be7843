"""What a node knows of the graph around it, and messages that arrive twice."""
from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any

from rclpy.node import Node
from rclpy.publisher import Publisher


def publishers_matched(node: Node) -> bool:
    """Every publisher of ``node`` is matched with every subscription of its topic that
    the node has discovered, so nothing it publishes now is lost to a late match."""
    return all(p.get_subscription_count() >= node.count_subscribers(p.topic_name) for p in node.publishers)


def subscribed_by(node: Node, publishers: Iterable[Publisher], names: Iterable[str]) -> bool:
    """Every node named in ``names`` (e.g. a recorder) subscribes to the topic of each of
    ``publishers``, as far as ``node`` has discovered the graph. With
    :func:`publishers_matched`, what ``node`` publishes now reaches them."""
    names = [n for n in names if n]
    for publisher in publishers:
        subscribers = {info.node_name for info in node.get_subscriptions_info_by_topic(publisher.topic_name)}
        if any(name not in subscribers for name in names):
            return False
    return True


class FirstDelivery:
    """Takes each message once when two subscriptions of one node (a latched and a volatile
    one) may both receive it: a message is identified by its publication's source timestamp
    and sequence number (the same on every subscription it reaches); the last ``memory``
    identities are kept."""

    def __init__(self, memory: int = 64) -> None:
        self._seen: deque[tuple[int, int | None]] = deque(maxlen=memory)

    def first(self, message_info: Mapping[str, Any]) -> bool:
        """True the first time a message with this ``message_info`` is seen."""
        key = (message_info.get("source_timestamp"), message_info.get("publication_sequence_number"))
        if key in self._seen:
            return False
        self._seen.append(key)
        return True


