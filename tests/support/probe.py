"""The test process's own rclpy node: :class:`Probe`.

Its own Context on the test's ROS domain (not the default context, no signal handlers),
spun in a background thread; it publishes, subscribes (keeping every message with its
wall receipt time and its writer's sequence number), reads /diagnostics statuses, calls
services and sets parameters.
"""
from __future__ import annotations

import atexit
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import rclpy
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import GetParameters, SetParameters, SetParametersAtomically
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerOptions

from support.processes import DOMAIN_VARIABLES
from tank_plant.ros.delivery import WithMessageInfo
from tank_plant.ros.names import DATA_QOS

#: Seconds a client waits for its first reply before it sends the request again (:meth:`Probe.call`).
FIRST_REPLY_WAIT = 3.0


@dataclass
class Received:
    wall: float  # time.monotonic() at receipt [s]
    msg: Any
    #: the writer's sequence number of the message (1, 2, ... per publisher: a gap is a lost
    #: message); 0 where the rmw gives none
    sequence: int = 0


class Probe:
    """The test's own rclpy node on the domain of ``env`` (or ``domain_id``)."""

    #: Probes not closed yet: a test that failed half-way may leave one, and a context still
    #: spinning when the interpreter exits aborts it ("terminate called without an active
    #: exception", exit 134 instead of pytest's status); they are closed at exit.
    _open: set["Probe"] = set()

    def __init__(self, env: dict[str, str], name: str = "probe", domain_id: int | None = None) -> None:
        # rmw_fastrtps reads these from the process environment when the participant is made.
        self._saved = {k: os.environ.get(k) for k in DOMAIN_VARIABLES}
        os.environ.update({k: env[k] for k in DOMAIN_VARIABLES})
        self.domain_id = int(env["ROS_DOMAIN_ID"]) if domain_id is None else domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.RLock()
        self.inbox: dict[str, list[Received]] = {}
        self.callbacks: dict[str, list[Callable[[Any], None]]] = {}
        self.subscriptions: dict[str, Any] = {}
        self._clients: dict[tuple[type, str], Any] = {}
        self._replied: set[tuple[type, str]] = set()  # the clients that have had a reply
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()
        Probe._open.add(self)

    def _spin(self) -> None:
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.02)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:  # noqa: BLE001 - the context was shut down under the executor
            if self.context.ok():
                raise

    @classmethod
    def close_all(cls) -> None:
        for probe in list(cls._open):
            probe.close()

    def close(self) -> None:
        Probe._open.discard(self)
        try:
            self.context.try_shutdown()
        finally:
            self._thread.join(2.0)
            try:
                self.executor.shutdown(timeout_sec=1.0)
                self.node.destroy_node()
            except Exception:  # noqa: BLE001 - already torn down with the context
                pass
            for k, v in self._saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    # -- topics --------------------------------------------------------------------------
    def subscribe(self, topic: str, msg_type: type, qos: QoSProfile = DATA_QOS,
                  callback: Callable[[Any], None] | None = None):
        """Keep every message of ``topic`` (a history deep enough for a whole test), and
        call ``callback(msg)`` with each."""
        with self.lock:
            self.inbox.setdefault(topic, [])
            if callback:
                self.callbacks.setdefault(topic, []).append(callback)

        def on_message(msg, info, topic=topic):
            with self.lock:
                self.inbox[topic].append(Received(time.monotonic(), msg, info.get("publication_sequence_number") or 0))
                callbacks = list(self.callbacks.get(topic, ()))
            for cb in callbacks:
                cb(msg)

        qos = QoSProfile(depth=10000, reliability=qos.reliability, durability=qos.durability, history=qos.history)
        sub = self.node.create_subscription(msg_type, topic, WithMessageInfo(on_message), qos)
        self.subscriptions[topic] = sub
        return sub

    def messages(self, topic: str, since: float = 0.0) -> list[Any]:
        with self.lock:
            return [r.msg for r in self.inbox.get(topic, []) if r.wall >= since]

    def received(self, topic: str, since: float = 0.0) -> list[Received]:
        with self.lock:
            return [r for r in self.inbox.get(topic, []) if r.wall >= since]

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.inbox.get(topic, []))

    def publisher(self, topic: str, msg_type: type, qos: QoSProfile = DATA_QOS):
        return self.node.create_publisher(msg_type, topic, qos)

    # -- diagnostics ------------------------------------------------------------------------
    def statuses(self, name: str, since: float = 0.0) -> list[dict[str, Any]]:
        """Every /diagnostics status of node ``name`` (e.g. /tank/controller) since ``since``
        (subscribe to /diagnostics first), as its values plus 'level' (int), 'message' and
        'wall' (receipt time)."""
        out = []
        for r in self.received("/diagnostics", since):
            for s in r.msg.status:
                if s.name == name:
                    values: dict[str, Any] = {kv.key: kv.value for kv in s.values}
                    values["level"] = int.from_bytes(s.level, "little") if isinstance(s.level, bytes) else int(s.level)
                    values["message"] = s.message
                    values["wall"] = r.wall
                    out.append(values)
        return out

    # -- services -------------------------------------------------------------------------
    def call(self, srv_type: type, name: str, request: Any, timeout: float = 10.0):
        """Call service ``name`` once it is there; the response. The client is made once per
        service and kept (a new client would discover the service again at every call).

        Until a client has had its first reply, a request whose reply does not come within
        :data:`FIRST_REPLY_WAIT` is sent again: the service is "available" as soon as the
        client has matched it, but rmw_fastrtps drops the reply when the *service's* response
        writer has not yet matched the client's response reader (rclpy warns "failed to send
        response (timeout)"; ros2/rmw_fastrtps#704). The stack's Fast DDS profile lets the
        service wait up to 1 s for that match; this covers a slower one. Once a reply has come,
        the match exists, and a request is sent once."""
        with self.lock:
            client = self._clients.get((srv_type, name))
            if client is None:
                client = self._clients[(srv_type, name)] = self.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise AssertionError(f"service {name} not available within {timeout} s")
        futures, sent = [client.call_async(request)], time.monotonic()
        deadline = sent + timeout
        while not any(f.done() for f in futures):
            now = time.monotonic()
            if now > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for the reply of {name}"
                                     f" (request sent {len(futures)} times)")
            if (srv_type, name) not in self._replied and now > sent + FIRST_REPLY_WAIT:
                futures.append(client.call_async(request))
                sent = now
            time.sleep(0.001)
        self._replied.add((srv_type, name))
        return next(f for f in futures if f.done()).result()

    def set_parameters(self, node: str, values: dict[str, Any], atomically: bool = False):
        """Set parameters of ``node`` through its service; returns the SetParametersResult list
        (one per parameter, or one for an atomic set)."""
        params = [parameter_msg(k, v) for k, v in values.items()]
        if atomically:
            reply = self.call(SetParametersAtomically, f"{node}/set_parameters_atomically",
                              SetParametersAtomically.Request(parameters=params))
            return [reply.result]
        reply = self.call(SetParameters, f"{node}/set_parameters", SetParameters.Request(parameters=params))
        return list(reply.results)

    def get_parameters(self, node: str, names: list[str]) -> dict[str, Any]:
        reply = self.call(GetParameters, f"{node}/get_parameters", GetParameters.Request(names=names))
        return {name: parameter_value_to_python(v) for name, v in zip(names, reply.values)}


def parameter_msg(name: str, value: Any) -> ParameterMsg:
    """rcl_interfaces/Parameter of a Python value (None: PARAMETER_NOT_SET, i.e. undeclare)."""
    if value is None:
        return Parameter(name, Parameter.Type.NOT_SET).to_parameter_msg()
    return Parameter(name, value=value).to_parameter_msg()


atexit.register(Probe.close_all)
