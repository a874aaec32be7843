"""ROS 2 node ``live``: a running tank in the Foxglove app and on the faceplate page, live.

``python -m tank_bringup_scripts.live [--namespace NS ...] [--host 127.0.0.1] [--port 8765]
[--allow-control] [--tls-cert PEM --tls-key PEM]`` starts a Foxglove WebSocket server (the
official SDK, subprotocol ``foxglove.sdk.v1``) and bridges every topic of each tank (``NS/level``,
``true_level``, ``state_estimate``, ``setpoint``, ``reference_trajectory``, ``inlet_flow``,
``applied_inlet_flow``, ``level_estimate``, ``disturbance_estimate``, ``predicted_level``,
``controller_mode``) and ``/diagnostics`` to a channel of its ROS 2 type: schema encoding
``ros2msg`` (:mod:`tank_bringup_scripts.ros2msg`), message encoding ``cdr``, the bytes as the
subscription received them (``raw=True``: nothing is deserialized on the way). On sim time
(``use_sim_time``) it broadcasts each ``/clock`` (the Time capability) and logs each message at
the sim time it arrived. The faceplate page (``faceplate/``, static files) is served over HTTP
on ``--http-port`` (default: the port after ``--port``) by the same process.

Control is off unless ``--allow-control``: then a client may publish ``NS/setpoint`` and
``NS/reference_trajectory`` (checked by :mod:`tank_bringup_scripts.client_input` before they
reach the graph), and the Parameters capability maps ``NS/controller.<name>`` to the
controller's parameters through its own parameter services, so the controller's validation
decides and a rejected value comes back with its reason as a status message. Every refusal is
also published on ``/diagnostics`` (WARN, name ``/live``). The protocol has no
authentication of its own: the server listens on 127.0.0.1 unless TLS is given.

A view must never delay control, nor cost much: the process runs under ``SCHED_IDLE`` (every
thread: rclpy's, Fast DDS's, the SDK's), so that it gets a core only when the loop's processes
leave one free (:func:`yield_to_the_loop`); it subscribes to sample data best effort
(:data:`VIEW_QOS`); and it spins in rclpy's EventsExecutor, which dispatches each message from
C++, where the SingleThreadedExecutor rebuilds its wait set of every subscription in Python at
each message (11 per tank: 0.8 ms of CPU a message for one tank, tens of ms for 100). On wall
time it does nothing at all during the loop's sample (``--forward after-flow``, the default):
it holds a tank's messages in the middleware, on subscriptions of a node of its own that no
executor spins (``live_held``), and a thread of its own takes and forwards them together after
the tank's flow (:mod:`tank_bringup_scripts.live_forwarding`), so that neither its threads nor
its clients' wake while the loop's level, estimate and flow are on their way; on sim time
(nothing waits on the wall clock) and with ``--forward at-arrival`` each message is forwarded
as it arrives. bench/live_results.md has the figures.
"""
from __future__ import annotations

import argparse
import ipaddress
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import foxglove
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from foxglove.websocket import Capability, Parameter as FoxgloveParameter, StatusLevel
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.node import Node
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock as ClockMsg

from tank_bringup_scripts.client_input import ClientState, advertised_command, check_levels, check_size, RATE
from tank_bringup_scripts.faceplate import FaceplateServer
from tank_bringup_scripts.live_forwarding import ForwardSchedule
from tank_bringup_scripts.live_options import DEFAULT_PORT
from tank_bringup_scripts.ros2msg import schema_text
from tank_mpc.reference import trajectory_profile
from tank_mpc.settings import load_mpc_settings
from tank_plant.ros.diagnostics import diagnostic_array, diagnostic_status
from tank_plant.ros.names import (
    CLOCK_SUBSCRIPTION_QOS, DATA_QOS, LATCHED_QOS, OBSERVER_QOS, STACK_TOPICS, Topics, message_class,
)
from tank_plant.ros.parameters import declare_tank_parameters
from tank_plant.ros.runner import EXECUTORS, run_node

#: The controller's parameters a client sees and sets (``NS/controller.<name>``).
CONTROLLER_PARAMETERS = ("mode", "manual_flow", "mpc.weight_tracking", "mpc.weight_input_rate", "mpc.horizon",
                         "estimate_timeout")
#: How long a parameter request waits for the controller's service [s].
SERVICE_TIMEOUT = 3.0
#: Beyond MAX_REMEMBERED clients, one not heard of for FORGET_AFTER s is forgotten (clients come and go).
MAX_REMEMBERED = 64
FORGET_AFTER = 10.0
#: Messages queued per client before the server drops the oldest (a client that does not read).
BACKLOG = 1024
#: The executor the node spins in (a key of tank_plant.ros.runner.EXECUTORS).
EXECUTOR = "events"
#: When the view forwards on wall time (``--forward``): after each tank's flow, or at each
#: message's arrival (as it did before; sim time always).
FORWARDS = ("after-flow", "at-arrival")
FORWARD = FORWARDS[0]


#: The view's subscriptions of sample data: the observers' best-effort profile (the fleet's live
#: process: 29.6 % of a core against 44.8 % with reliable ones).
VIEW_QOS = OBSERVER_QOS


def view_qos(offered: QoSProfile) -> QoSProfile:
    """The view's QoS for a topic whose publishers offer ``offered``: latched topics as offered
    (the view needs their last value), the others :data:`VIEW_QOS`."""
    return offered if offered.durability == DurabilityPolicy.TRANSIENT_LOCAL else VIEW_QOS


def bridged_topics(namespaces: list[str]) -> list[tuple[str, str, object]]:
    """(absolute topic, type, QoS) of everything the server bridges: each tank's topics, /diagnostics once."""
    topics = [(f"{ns}/{name}", type_name, qos) for ns in namespaces for name, type_name, qos in STACK_TOPICS
              if not name.startswith("/")]
    return topics + [(Topics.DIAGNOSTICS, type_name, qos) for name, type_name, qos in STACK_TOPICS
                     if name == Topics.DIAGNOSTICS]


class LiveNode(Node):
    """See the module docstring."""

    def __init__(self, options: argparse.Namespace, **kwargs) -> None:
        super().__init__("live", **kwargs)
        self.tank = declare_tank_parameters(self)
        self.settings = load_mpc_settings()
        self.options = options
        self.namespaces = options.namespace
        self.sim_time = bool(self.get_parameter("use_sim_time").value)
        self.channels: dict[str, foxglove.Channel] = {}
        hold = not self.sim_time and options.forward == "after-flow"
        self.held_node = Node(f"{self.get_name()}_held", context=self.context, start_parameter_services=False,
                              enable_rosout=False) if hold else None
        #: Per tank (and None: /diagnostics, forwarded with every tank), the held subscriptions and their channels.
        self._held: dict[str | None, list[tuple]] = {}
        for topic, type_name, qos in bridged_topics(self.namespaces):
            schema = foxglove.Schema(name=type_name, encoding="ros2msg", data=schema_text(type_name).encode())
            channel = foxglove.Channel(topic, schema=schema, message_encoding="cdr")
            self.channels[topic] = channel
            ns, _, name = topic.rpartition("/")
            ns = ns if ns in self.namespaces else None
            if hold and name != Topics.INLET_FLOW:
                subscription = self.held_node.create_subscription(
                    message_class(type_name), topic, self._forward(channel), view_qos(qos), raw=True)
                self._held.setdefault(ns, []).append((subscription, channel))
            else:
                callback = self._forward_flow(channel, ns) if hold else self._forward(channel)
                self.create_subscription(message_class(type_name), topic, callback, view_qos(qos), raw=True)
        self._schedule = ForwardSchedule(self.namespaces, self.tank.T_s, time.monotonic())
        self._schedule_changed = threading.Condition()
        self._stopping = False
        self._forwarder = threading.Thread(target=self._forward_held, name="live_forward", daemon=True)
        if hold:
            self._forwarder.start()
        self.pub_diagnostics = self.create_publisher(DiagnosticArray, Topics.DIAGNOSTICS, DATA_QOS)
        self.command_publishers = {}
        self.parameter_clients = {}
        self._client_channels: dict[tuple[int, int], tuple] = {}
        self._client_states: dict[int, ClientState] = {}
        self._lock = threading.Lock()
        capabilities = [Capability.Time] if self.sim_time else []
        if options.allow_control:
            capabilities += [Capability.ClientPublish, Capability.Parameters]
            for ns in self.namespaces:
                for name, type_name in ((Topics.SETPOINT, "std_msgs/msg/Float64"),
                                        (Topics.REFERENCE_TRAJECTORY, "trajectory_msgs/msg/JointTrajectory")):
                    self.command_publishers[f"{ns}/{name}"] = self.create_publisher(
                        message_class(type_name), f"{ns}/{name}", LATCHED_QOS)
                self.parameter_clients[ns] = (self.create_client(GetParameters, f"{ns}/controller/get_parameters"),
                                              self.create_client(SetParameters, f"{ns}/controller/set_parameters"))
        if self.sim_time:
            self.create_subscription(ClockMsg, Topics.CLOCK, self._on_clock, CLOCK_SUBSCRIPTION_QOS)
        tls = {}
        if options.tls_cert:
            tls = {"tls_cert": Path(options.tls_cert).read_bytes(), "tls_key": Path(options.tls_key).read_bytes()}
        self.server = foxglove.start_server(
            name="tank live", host=options.host, port=options.port, capabilities=capabilities,
            server_listener=Listener(self), supported_encodings=["cdr"], message_backlog_size=BACKLOG, **tls)
        scheme = "wss" if tls else "ws"
        self.url = f"{scheme}://{options.host}:{self.server.port}"
        self.faceplate = FaceplateServer(options.host, options.http_port, self._page_config, options.tls_cert,
                                         options.tls_key)
        self.get_logger().info(f"live server {self.url}, faceplate {self.faceplate.url}, tanks "
                               f"{' '.join(self.namespaces)}, control {'allowed' if options.allow_control else 'off'}")
        print(f"live ready: {self.url} faceplate {self.faceplate.url}", flush=True)

    def _page_config(self) -> dict:
        """What the faceplate page needs to know: the server, the tanks and their limits."""
        t, s = self.tank, self.settings
        return {"url": self.url, "namespaces": self.namespaces, "allow_control": self.options.allow_control,
                "height": t.h_max, "radius_top": t.R1, "radius_bottom": t.R2, "q_min": t.q_min, "q_max": t.q_max,
                "level_min": s.h_min, "level_max": s.h_max, "sample_time": t.T_s}

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _forward(self, channel: foxglove.Channel) -> Callable[[bytes], None]:
        def forward(data: bytes) -> None:
            channel.log(data, log_time=self._now_ns())
        return forward

    def _forward_flow(self, channel: foxglove.Channel, namespace: str) -> Callable[[bytes], None]:
        """A tank's flow: forwarded, and the tank's held messages due (:class:`ForwardSchedule`)."""
        def forward(data: bytes) -> None:
            channel.log(data, log_time=self._now_ns())
            with self._schedule_changed:
                self._schedule.flow(namespace, time.monotonic())
                self._schedule_changed.notify()
        return forward

    def _forward_held(self) -> None:
        """The forwarding thread: each due tank's held messages (and /diagnostics'), as they were
        received, each logged at its arrival time."""
        while True:
            with self._schedule_changed:
                while not self._stopping and not (due := self._schedule.due(time.monotonic())):
                    self._schedule_changed.wait(max(self._schedule.next_time() - time.monotonic(), 0.0))
                if self._stopping:
                    return
            for ns in (*due, None):
                for subscription, channel in self._held.get(ns, ()):
                    while (taken := self._take(subscription)) is not None:
                        data, info = taken
                        channel.log(data, log_time=info["received_timestamp"])

    @staticmethod
    def _take(subscription):
        """The oldest held message of ``subscription`` and its info, or None (as rclpy's executors take)."""
        with subscription.handle:
            return subscription.handle.take_message(subscription.msg_type, subscription.raw)

    def _on_clock(self, msg: ClockMsg) -> None:
        self.server.broadcast_time(msg.clock.sec * 1_000_000_000 + msg.clock.nanosec)

    # -- refusals --------------------------------------------------------------------------------
    def _client(self, client_id: int, now: float) -> ClientState:
        """The state of a client (see MAX_REMEMBERED); called with the lock held."""
        if client_id not in self._client_states and len(self._client_states) >= MAX_REMEMBERED:
            gone = {k for k, c in self._client_states.items() if now - c.seen > FORGET_AFTER}
            for key in gone:
                del self._client_states[key]
            for key in [k for k in self._client_channels if k[0] in gone]:
                del self._client_channels[key]
        client = self._client_states.setdefault(client_id, ClientState(now))
        client.seen = now
        return client

    def refuse(self, client_id: int, kind: str, reason: str) -> None:
        """A refused client input: a status message to the clients and a WARN on /diagnostics,
        within the client's status rate limit (the next one counts those left out)."""
        now = time.monotonic()
        with self._lock:
            client = self._client(client_id, now)
            if not client.statuses.allow(now):
                client.unreported += 1
                return
            unreported, client.unreported = client.unreported, 0
        text = f"client {client_id}: {reason}" + (f" (and {unreported} more refused)" if unreported else "")
        self.server.publish_status(text, StatusLevel.Error, f"refused-{client_id}-{kind}")
        status = diagnostic_status("/live", "live", DiagnosticStatus.WARN, text,
                                   {"client": client_id, "refused_unreported": unreported, "kind": kind})
        self.pub_diagnostics.publish(diagnostic_array(self, status))
        self.get_logger().warning(text, throttle_duration_sec=1.0)

    # -- client publications ---------------------------------------------------------------------
    def advertise(self, client_id: int, channel) -> None:
        try:
            _, command = advertised_command(channel.topic, channel.encoding, channel.schema_name, self.namespaces)
        except ValueError as exc:
            self.refuse(client_id, "advertise", str(exc))
            return
        with self._lock:
            self._client(client_id, time.monotonic())
            self._client_channels[(client_id, channel.id)] = (channel.topic, command)

    def unadvertise(self, client_id: int, channel_id: int) -> None:
        self._client_channels.pop((client_id, channel_id), None)

    def message(self, client_id: int, channel_id: int, data: bytes) -> None:
        entry = self._client_channels.get((client_id, channel_id))
        if entry is None:
            self.refuse(client_id, "channel", f"refused a message on client channel {channel_id}: not advertised, "
                                              "or refused when it was")
            return
        now = time.monotonic()
        with self._lock:
            allowed = self._client(client_id, now).messages.allow(now)
        if not allowed:
            self.refuse(client_id, "rate", f"refused messages beyond {RATE:g} a second")
            return
        topic, command = entry
        try:
            check_size(command, len(data))
            msg = deserialize_message(data, message_class(command.type_name))
            if command.topic == Topics.SETPOINT:
                check_levels([msg.data], self.settings.h_min, self.settings.h_max, "setpoint")
            else:
                points = [(p.time_from_start.sec + p.time_from_start.nanosec * 1e-9, p.positions) for p in msg.points]
                profile = trajectory_profile(0.0, points)
                check_levels(list(profile.levels), self.settings.h_min, self.settings.h_max, "trajectory level")
        except Exception as exc:  # noqa: BLE001 - a CDR that does not decode raises from C; every reason is refused
            self.refuse(client_id, "message", f"{topic}: {exc}")
            return
        self.command_publishers[topic].publish(msg)

    # -- parameters -------------------------------------------------------------------------------
    def _call(self, client, request):
        """The response of a service call, or None after SERVICE_TIMEOUT s (the executor spins elsewhere)."""
        if not client.service_is_ready():
            return None
        done = threading.Event()
        future = client.call_async(request)
        future.add_done_callback(lambda _f: done.set())
        if not done.wait(SERVICE_TIMEOUT):
            client.remove_pending_request(future)
            return None
        return future.result()

    def get_parameters(self, names: list[str]) -> list[FoxgloveParameter]:
        wanted: dict[str, list[str]] = {}
        for full in names or [f"{ns}/controller.{p}" for ns in self.namespaces for p in CONTROLLER_PARAMETERS]:
            ns, _, name = full.partition("/controller.")
            if ns in self.parameter_clients and name in CONTROLLER_PARAMETERS:
                wanted.setdefault(ns, []).append(name)
        values = []
        for ns, params in wanted.items():
            response = self._call(self.parameter_clients[ns][0], GetParameters.Request(names=params))
            if response is None:
                continue
            for name, value in zip(params, response.values):
                values.append(FoxgloveParameter(f"{ns}/controller.{name}", value=parameter_value_to_python(value)))
        return values

    def set_parameters(self, client_id: int, parameters: list[FoxgloveParameter]) -> list[FoxgloveParameter]:
        for p in parameters:
            ns, _, name = p.name.partition("/controller.")
            if ns not in self.parameter_clients or name not in CONTROLLER_PARAMETERS:
                self.refuse(client_id, "parameter", f"refused parameter {p.name!r}: a client may set only "
                                                    f"NS/controller.{{{', '.join(CONTROLLER_PARAMETERS)}}}")
                continue
            current = self.get_parameters([p.name])
            value = p.get_value()
            if current and isinstance(current[0].get_value(), float) and isinstance(value, int) \
                    and not isinstance(value, bool):
                value = float(value)
            try:
                message = Parameter(name, value=value).to_parameter_msg()
            except (TypeError, ValueError) as exc:
                self.refuse(client_id, "parameter", f"refused parameter {p.name!r} = {value!r}: {exc}")
                continue
            response = self._call(self.parameter_clients[ns][1], SetParameters.Request(parameters=[message]))
            if response is None:
                self.refuse(client_id, "parameter", f"parameter {p.name!r}: the controller did not answer")
            elif not response.results[0].successful:
                self.refuse(client_id, "parameter", f"refused parameter {p.name!r} = {value!r}: "
                                                    f"{response.results[0].reason}")
        return self.get_parameters([p.name for p in parameters])

    def destroy_node(self) -> None:
        with self._schedule_changed:
            self._stopping = True
            self._schedule_changed.notify()
        if self._forwarder.is_alive():
            self._forwarder.join()
        if self.held_node is not None:
            self.held_node.destroy_node()
        self.faceplate.stop()
        self.server.stop()
        super().destroy_node()


class Listener(foxglove.ServerListener):
    """The server's callbacks (its threads) handed to the node."""

    def __init__(self, node: LiveNode) -> None:
        self.node = node

    def on_client_advertise(self, client, channel) -> None:
        self.node.advertise(client.id, channel)

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self.node.unadvertise(client.id, client_channel_id)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        self.node.message(client.id, client_channel_id, data)

    def on_get_parameters(self, client, param_names: list[str], request_id: str | None = None):
        return self.node.get_parameters(param_names)

    def on_set_parameters(self, client, parameters, request_id: str | None = None):
        return self.node.set_parameters(client.id, parameters)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="live", description=__doc__.splitlines()[0])
    parser.add_argument("--namespace", nargs="+", default=["/tank"], help="the tanks' namespaces")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (another than a loopback "
                        "address only with --tls-cert and --tls-key)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="the Foxglove WebSocket port (0: any free)")
    parser.add_argument("--http-port", type=int, help="the faceplate page's port (default: --port + 1; 0: any free)")
    parser.add_argument("--allow-control", action="store_true",
                        help="clients may publish setpoints and trajectories and set the controller's parameters")
    parser.add_argument("--tls-cert", help="PEM certificate: the server speaks wss and https")
    parser.add_argument("--tls-key", help="PEM private key of --tls-cert")
    parser.add_argument("--executor", choices=EXECUTORS, default=EXECUTOR,
                        help=f"rclpy executor (default {EXECUTOR}: see the module's docstring)")
    parser.add_argument("--forward", choices=FORWARDS, default=FORWARD,
                        help=f"on wall time, forward a tank's messages after its flow or at their arrival (default "
                             f"{FORWARD}: see the module's docstring)")
    return parser


def parse_options(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    options = parser.parse_args(argv)
    options.namespace = ["/" + ns.strip("/") for ns in options.namespace]
    if bool(options.tls_cert) != bool(options.tls_key):
        parser.error("--tls-cert and --tls-key go together")
    try:
        loopback = options.host == "localhost" or ipaddress.ip_address(options.host).is_loopback
    except ValueError:
        loopback = False
    if not loopback and not options.tls_cert:
        parser.error(f"--host {options.host}: the protocol has no authentication of its own; another address than "
                     "127.0.0.1 only with --tls-cert and --tls-key")
    if options.http_port is None:
        options.http_port = options.port + 1 if options.port else 0
    return options


def yield_to_the_loop() -> None:
    """Every thread of this process under ``SCHED_IDLE``: the kernel runs it only on a core that
    no other policy's task wants, and a waking loop process preempts it at once. The threads that
    exist already (the imports start some: 4 in all after them) are set one by one; those that
    rclpy, Fast DDS and the SDK start later inherit it from their creator."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), os.SCHED_IDLE, os.sched_param(0))
        except ProcessLookupError:  # a thread that ended meanwhile
            pass


def main(args: list[str] | None = None) -> int:
    from rclpy.utilities import remove_ros_args

    argv = sys.argv if args is None else args
    options = parse_options(remove_ros_args(argv)[1:])
    yield_to_the_loop()
    return run_node(lambda: LiveNode(options), argv, default_executor=EXECUTOR)


if __name__ == "__main__":
    raise SystemExit(main())
