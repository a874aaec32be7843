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
    """Takes each message once, newest publication last, when two subscriptions of one node
    (a latched and a volatile one) may both receive it.

    A message is identified by its publication's source timestamp and sequence number (the
    same on every subscription it reaches); the last ``memory`` identities are kept. A
    reliable writer that keeps only its last message (a latched publisher, depth 1) may
    replace a message before it reached one of the two readers; that reader then delivers
    only the newer message, and the other reader's copy of the older one can come after it.
    So a message whose source timestamp is older than that of the newest message taken is
    not taken either: of two references published one after the other, the later one stays
    in force, as on a single subscription. (The source timestamps are the publishers' wall
    clocks: across hosts, as synchronised as those clocks.)"""

    def __init__(self, memory: int = 64) -> None:
        self._seen: deque[tuple[int, int | None]] = deque(maxlen=memory)
        self._newest: int | None = None  # source timestamp of the newest message taken [ns]

    def first(self, message_info: Mapping[str, Any]) -> bool:
        """True the first time a message with this ``message_info`` is seen, unless it was
        published before the newest message taken."""
        stamp = message_info.get("source_timestamp")
        key = (stamp, message_info.get("publication_sequence_number"))
        if key in self._seen or (stamp is not None and self._newest is not None and stamp < self._newest):
            return False
        self._seen.append(key)
        if stamp is not None:  # not older than the newest taken (refused above): the newest now
            self._newest = stamp
        return True


