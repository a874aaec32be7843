"""Which publishers the plant takes ``inlet_flow`` commands from (no rclpy).

Defence in depth on one host: with ``command_sources`` = ``controller`` (the default) a
command is applied only if its publisher's GID is, as the ROS graph reports it, an endpoint
of the node ``controller`` in the plant's own namespace; ``any`` takes every publisher's
(an operator commanding the valve by hand). The graph is read again when a command comes
from a GID not in the last reading or whose node the graph did not know yet, or when the
number of matched publishers has changed, at most once per ``refresh_interval`` wall
seconds: a flood from a foreign publisher costs no graph queries, and a controller that
restarts (a new GID) is recognised at its first command. A command whose publisher's node
the graph does not know yet waits for it (at most ``unattributed_wait`` s): the endpoint
of a new participant is matched, and may deliver, before the participant's list of nodes
reaches the graph.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TypeVar

#: The values of the plant parameter ``command_sources``.
CONTROLLER, ANY = "controller", "any"
COMMAND_SOURCES = (CONTROLLER, ANY)
#: The node whose publisher commands the plant of its namespace.
CONTROLLER_NODE = "controller"
#: How often at most the graph is read for an unknown publisher [wall s].
REFRESH_INTERVAL = 0.1
#: How long a command waits for the graph to name its publisher's node [wall s].
UNATTRIBUTED_WAIT = 1.0
#: The node name the ROS graph (rmw_dds_common) reports for an endpoint whose node it does
#: not know yet: its participant's node list has not arrived.
UNKNOWN_NODE_NAME = "_NODE_NAME_UNKNOWN_"
T = TypeVar("T")


@dataclass(frozen=True)
class Publisher:
    """A publisher of the command topic as the graph reports it."""

    gid: bytes
    node_name: str
    node_namespace: str

    @property
    def known(self) -> bool:
        return self.node_name != UNKNOWN_NODE_NAME

    @property
    def node(self) -> str:
        """The node's fully qualified name, e.g. ``/tank/controller``."""
        return f"{self.node_namespace.rstrip('/')}/{self.node_name}"


def check_command_sources(value: object) -> str | None:
    """The reason ``value`` is no value of ``command_sources``, or None."""
    if value not in COMMAND_SOURCES:
        return f"command_sources must be one of {', '.join(COMMAND_SOURCES)}, got {value!r}"
    return None


class CommandSources:
    """Decides, per command, whether its publisher (by GID) may command the valve.

    ``policy`` a value of :data:`COMMAND_SOURCES`; ``namespace`` the plant's (e.g.
    ``/tank``); ``graph()`` the publishers of the command topic as the graph reports them
    now. A command whose publisher the graph does not know yet (the endpoint is matched
    before its participant's node list has come) waits, the newest one per publisher, until
    the graph says (:meth:`settle`), at most ``unattributed_wait`` s, and is refused after
    that. ``refused`` counts the commands refused, ``last_refused`` names the last sender."""

    def __init__(self, policy: str, namespace: str, graph: Callable[[], Iterable[Publisher]],
                 refresh_interval: float = REFRESH_INTERVAL, unattributed_wait: float = UNATTRIBUTED_WAIT) -> None:
        reason = check_command_sources(policy)
        if reason:
            raise ValueError(reason)
        self.policy = policy
        self.namespace = "/" + namespace.strip("/")
        self.refresh_interval, self.unattributed_wait = refresh_interval, unattributed_wait
        self._graph = graph
        self._publishers: dict[bytes, Publisher] = {}
        self._read_at = -math.inf  # wall time of the last reading [s]
        self._matched: int | None = None  # matched publishers at the last reading
        self._pending: dict[bytes, _Pending] = {}
        self.refused = 0
        self.last_refused = ""

    @property
    def controller(self) -> str:
        """The node whose commands are taken, e.g. ``/tank/controller``."""
        return f"{self.namespace.rstrip('/')}/{CONTROLLER_NODE}"

    @property
    def pending(self) -> bool:
        """Commands wait for the graph to name their publisher's node."""
        return bool(self._pending)

    def refresh(self, now: float, matched: int) -> None:
        """Read the graph (at wall time ``now`` [s], with ``matched`` publishers matched)."""
        self._publishers = {p.gid: p for p in self._graph()}
        self._read_at, self._matched = now, matched

    def controller_known(self) -> bool:
        """The last reading of the graph holds a publisher of the controller (``any``: any
        publisher)."""
        return any(self._allowed(p) for p in self._publishers.values())

    def _allowed(self, publisher: Publisher) -> bool:
        return self.policy == ANY or (publisher.node_name == CONTROLLER_NODE
                                      and "/" + publisher.node_namespace.strip("/") == self.namespace)

    def _read_if_due(self, now: float, matched: int) -> None:
        if now - self._read_at >= self.refresh_interval:
            self.refresh(now, matched)

    def _refuse(self, gid: bytes, count: int = 1) -> None:
        publisher = self._publishers.get(gid)
        self.refused += count
        self.last_refused = publisher.node if publisher is not None and publisher.known else \
            f"publisher {gid.hex()} (its node not in the graph)"

    def offer(self, command: T, gid: bytes, now: float, matched: int) -> list[T]:
        """A command from the publisher ``gid``, received at wall time ``now`` [s] while
        ``matched`` publishers are matched: ``[command]`` if it is to be applied now, else
        ``[]`` (refused, or waiting for the graph)."""
        if self.policy == ANY:
            return [command]
        publisher = self._publishers.get(gid)
        if publisher is None or not publisher.known or matched != self._matched:
            self._read_if_due(now, matched)
            publisher = self._publishers.get(gid)
        if publisher is not None and self._allowed(publisher):
            self._pending.pop(gid, None)  # superseded
            return [command]
        if publisher is not None and publisher.known:
            self._refuse(gid)
            return []
        waiting = self._pending.get(gid)
        self._pending[gid] = _Pending(command, now if waiting is None else waiting.since,
                                      1 if waiting is None else waiting.count + 1)
        return []

    def settle(self, now: float, matched: int) -> list[T]:
        """The waiting commands (see the class) the graph now attributes to the controller,
        to apply now; those it attributes to another node, or to none for longer than
        ``unattributed_wait``, are refused."""
        self._read_if_due(now, matched)
        taken = []
        for gid, waiting in list(self._pending.items()):
            publisher = self._publishers.get(gid)
            if publisher is not None and self._allowed(publisher):
                taken.append(waiting.command)
            elif (publisher is not None and publisher.known) or now - waiting.since >= self.unattributed_wait:
                self._refuse(gid, waiting.count)
            else:
                continue
            del self._pending[gid]
        return taken


@dataclass(frozen=True)
class _Pending:
    command: object  # the newest command of the publisher
    since: float  # wall time the first of them came [s]
    count: int  # how many came
