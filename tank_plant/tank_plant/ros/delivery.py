"""Subscription callbacks that get the message info (DDS source and reception timestamps)."""
from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any


class WithMessageInfo:
    """A subscription callback that calls ``callback(msg, message_info)``, ``message_info``
    rclpy's dict (``source_timestamp``: when the writer published, ``received_timestamp``:
    when this reader got it, both [ns] on the system clock). It declares the signature
    (msg, message_info), so rclpy passes the info; rclpy's wait-set executors call it with
    the two, the EventsExecutor of rclpy 7.1 (Jazzy) with the pair as one tuple: both calls
    are accepted."""

    __signature__ = inspect.Signature([inspect.Parameter(name, inspect.Parameter.POSITIONAL_ONLY)
                                       for name in ("msg", "message_info")])

    def __init__(self, callback: Callable[[Any, dict], None]) -> None:
        self.callback = callback

    def __call__(self, *delivery) -> None:
        msg, message_info = delivery if len(delivery) == 2 else delivery[0]
        self.callback(msg, message_info)
