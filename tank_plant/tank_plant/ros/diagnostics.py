"""Building the nodes' /diagnostics messages."""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

#: Wall seconds between a node's regular statuses on /diagnostics.
STATUS_PERIOD = 1.0
#: Wall seconds between its statuses while it waits for its connections (until the first
#: sample), so that a run script sees a connected stack within this long.
STARTUP_STATUS_PERIOD = 0.1


def diagnostic_status(name: str, hardware_id: str, level: bytes, message: str, values: Mapping[str, Any]) -> DiagnosticStatus:
    return DiagnosticStatus(
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=k, value=_format(v)) for k, v in values.items()],
    )


def diagnostic_array(node: Node, status: DiagnosticStatus) -> DiagnosticArray:
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg


def _format(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


