"""What the live server takes from a Foxglove client, decided without rclpy or a server.

A client (with ``--allow-control``) may publish only a tank's ``setpoint`` (std_msgs/Float64)
and ``reference_trajectory`` (trajectory_msgs/JointTrajectory), CDR-encoded as ROS 2 sends
them; any other topic, type or encoding is refused when it is advertised. Each message is
checked before it reaches the graph: its size (at most :data:`COMMANDS`' bytes), the client's
rate (at most :data:`RATE` messages a second, :data:`BURST` at once: a token bucket), and its
levels (finite, within the controller's level bounds). Every refusal has its reason, which
the server sends back as a status message.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from tank_mpc.reference import MAX_TRAJECTORY_BYTES
from tank_plant.ros.names import Topics

#: A client's publications: at most RATE a second on average, BURST in a row.
RATE = 10.0
BURST = 10.0
#: The status messages about one client's refused input: at most STATUS_RATE a second,
#: STATUS_BURST in a row (a flood is refused quietly; the next status counts what was refused meanwhile).
STATUS_RATE = 5.0
STATUS_BURST = 20.0
#: CDR of a std_msgs/Float64: 4 bytes of encapsulation header, 4 of padding at most, 8 of data.
SETPOINT_BYTES = 16
ENCODING = "cdr"


@dataclass(frozen=True)
class Command:
    """A topic a client may publish: relative ``topic``, its ROS 2 ``type_name``, ``max_bytes``."""

    topic: str
    type_name: str
    max_bytes: int


COMMANDS = {c.topic: c for c in (Command(Topics.SETPOINT, "std_msgs/msg/Float64", SETPOINT_BYTES),
                                 Command(Topics.REFERENCE_TRAJECTORY, "trajectory_msgs/msg/JointTrajectory",
                                         MAX_TRAJECTORY_BYTES))}


def same_type(schema_name: str, type_name: str) -> bool:
    """``pkg/Name`` and ``pkg/msg/Name`` name the same type."""
    package, _, name = type_name.split("/")
    return schema_name in (type_name, f"{package}/{name}")


def advertised_command(topic: str, encoding: str, schema_name: str, namespaces: list[str]) -> tuple[str, Command]:
    """(namespace, command) of a client's advertisement; ValueError with the reason when refused."""
    namespace, _, relative = topic.rpartition("/")
    if namespace not in namespaces or relative not in COMMANDS:
        allowed = ", ".join(f"{ns}/{t}" for ns in namespaces for t in COMMANDS)
        raise ValueError(f"refused client channel {topic!r}: a client may publish only {allowed}")
    command = COMMANDS[relative]
    if encoding != ENCODING:
        raise ValueError(f"refused client channel {topic!r}: encoding {encoding!r}, expected {ENCODING!r}")
    if not same_type(schema_name, command.type_name):
        raise ValueError(f"refused client channel {topic!r}: schema {schema_name!r}, expected {command.type_name!r}")
    return namespace, command


def check_size(command: Command, size: int) -> None:
    if size > command.max_bytes:
        raise ValueError(f"refused {command.topic}: {size} bytes, more than the {command.max_bytes} it may have")


def check_levels(levels: list[float], h_min: float, h_max: float, what: str) -> None:
    """ValueError unless every level is a finite number in [h_min, h_max] [m]."""
    for level in levels:
        if not (isinstance(level, float) and math.isfinite(level) and h_min <= level <= h_max):
            raise ValueError(f"refused {what} {level!r}: a level must be a finite number in [{h_min}, {h_max}] m")


class RateLimit:
    """A token bucket: :meth:`allow` is True for at most ``burst`` calls at once and ``rate`` a second."""

    def __init__(self, rate: float = RATE, burst: float = BURST) -> None:
        self.rate, self.burst = rate, burst
        self.tokens, self.last = burst, -math.inf

    def allow(self, now: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate) if self.last > -math.inf \
            else self.burst
        self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class ClientState:
    """What the server keeps of one client: its publication and status rate limits, how many
    refusals went without a status message since the last one, and when it was last heard of."""

    def __init__(self, now: float) -> None:
        self.messages = RateLimit(RATE, BURST)
        self.statuses = RateLimit(STATUS_RATE, STATUS_BURST)
        self.unreported = 0
        self.seen = now
