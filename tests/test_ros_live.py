"""The live server through a real WebSocket client (``websockets``, the protocol spoken by the
test itself): the channels and their ros2msg schemas are advertised; in a 200-sample lockstep
run the values decoded with the advertised schemas equal the bag's, sample for sample; with
``--allow-control`` a client setpoint and a parameter take effect (seen on /diagnostics),
without it both are refused; bad client input is refused with a status message and changes
nothing; the live process yields to the loop (SCHED_IDLE) and, on wall time, forwards a sample
only after its flow."""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time

import psutil
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from support.bags import PER_SAMPLE, read_mcap
from support.foxglove_client import FoxgloveClient, free_port
from support.probe import Probe
from support.processes import NodeProcess, wait_for
from tank_bringup_scripts.client_input import BURST, RATE
from tank_plant.ros.names import STACK_TOPICS, message_class

pytestmark = [pytest.mark.ros]

SAMPLES = 200
T_S = 2.0
NS = "/tank"
TOPICS = [f"{NS}/{name}" for name, _, _ in STACK_TOPICS if not name.startswith("/")] + ["/diagnostics"]


def start_run(env, tmp_path, port: int, *options: str) -> NodeProcess:
    return NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--quiet", "--live", str(port),
                        "--domain-id", env["ROS_DOMAIN_ID"], *options], env, tmp_path / "run.log")


def controller_status(client: FoxgloveClient, since: int = 0) -> list[dict[str, str]]:
    """The controller's per-sample statuses the client got on /diagnostics (after message ``since``)."""
    out = []
    for _, msg in client.decoded("/diagnostics")[since:]:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name == f"{NS}/controller" and "t_s" in values:
                out.append(values)
    return out


def test_lockstep_values_through_the_server_equal_the_bag(ros_env, tmp_path):
    port, bag = free_port(), tmp_path / "bag"
    run = start_run(ros_env, tmp_path, port, "--clock", "lockstep", "--duration", str(SAMPLES * T_S),
                    "--bag", str(bag), "--wait-for-subscriber", "gate")
    client = gate = None
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=90)
        client.wait_channels(TOPICS)
        (info,) = client.ops("serverInfo")
        assert "time" in info["capabilities"] and "clientPublish" not in info["capabilities"], info
        for topic, type_name in ((f"{NS}/{n}", t) for n, t, _ in STACK_TOPICS if not n.startswith("/")):
            channel = client.channel(topic)
            assert (channel["schemaName"], channel["schemaEncoding"], channel["encoding"]) == (type_name, "ros2msg", "cdr")
        assert "MSG: diagnostic_msgs/KeyValue" in client.channel("/diagnostics")["schema"]
        client.subscribe(TOPICS)
        # the subscription is in force once a status comes through it; then the plant may start
        wait_for(lambda: client.decoded("/diagnostics"), 60, "a /diagnostics message through the server")
        gate = Probe(ros_env, name="gate")
        for name, type_name, qos in STACK_TOPICS:
            gate.subscribe(name if name.startswith("/") else f"{NS}/{name}", message_class(type_name), qos)
        assert run.wait(240) == 0, run.output()[-3000:]
        wait_for(lambda: len(client.decoded(f"{NS}/inlet_flow")) >= SAMPLES, 10, "every flow through the server")
    finally:
        if gate is not None:
            gate.close()
        if client is not None:
            client.close()
        run.stop()
    recorded = read_mcap(bag)
    for name in PER_SAMPLE:
        topic = f"{NS}/{name}"
        live, bagged = [m for _, m in client.decoded(topic)], [m for _, _, m in recorded[topic]]
        assert len(live) == len(bagged) == SAMPLES, (topic, len(live), len(bagged))
        if name == "state_estimate":
            assert [list(m.position) for m in live] == [list(m.position) for m in bagged]
            assert [list(m.name) for m in live] == [list(m.name) for m in bagged]
        elif name == "predicted_level":
            assert [[list(p.positions) for p in m.points] for m in live] == \
                   [[list(p.positions) for p in m.points] for m in bagged]
        else:
            assert [m.data for m in live] == [m.data for m in bagged], topic
    # sim time broadcast: the plant's /clock, up to the last sample's
    assert client.times and max(client.times) >= (SAMPLES - 1) * T_S * 1e9
    # logged at the sim time of their sample (the true level of sample k at t_k)
    times = [t for t, _ in client.decoded(f"{NS}/true_level")]
    assert times == sorted(times) and times[-1] >= (SAMPLES - 1) * T_S * 1e9
    print(f"{SAMPLES} samples of {len(PER_SAMPLE)} topics through the server equal the bag's; "
          f"{len(client.times)} time broadcasts")


@contextlib.contextmanager
def accelerated_run(env, tmp_path, topics: list[str], *options: str):
    """An accelerated run with the live server (and ``options``), and a client subscribed to
    ``topics`` (/diagnostics among them) that has seen the controller's first samples."""
    port = free_port()
    run = start_run(env, tmp_path, port, "--clock", "accelerated", "--rate", "5", "--duration", "100000", *options)
    client = None
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=90)
        client.wait_channels(TOPICS)
        client.subscribe(topics)
        wait_for(lambda: len(controller_status(client)) >= 2, 90, "two controller samples through the server")
        yield run, client, port
    finally:
        if client is not None:
            client.close()
        run.stop()


@pytest.fixture
def controlled_run(ros_env, tmp_path):
    """An accelerated run with the live server and --allow-control (see :func:`accelerated_run`)."""
    with accelerated_run(ros_env, tmp_path, ["/diagnostics", f"{NS}/inlet_flow"], "--allow-control") as started:
        yield started


def float64(value: float) -> bytes:
    return serialize_message(Float64(data=value))


def wait_status(client: FoxgloveClient, before: int, text: str, timeout: float = 10.0) -> str:
    """The first status message after the first ``before`` that contains ``text``."""
    def found():
        return [s for s in client.statuses()[before:] if text in s]
    wait_for(found, timeout, f"a status message with {text!r} (got {client.statuses()[before:]})")
    return found()[0]


def test_control_allowed_and_bad_input_refused(controlled_run):
    run, client, _ = controlled_run
    setpoint = client.advertise(f"{NS}/setpoint", "std_msgs/msg/Float64")
    client.publish(setpoint, float64(1.2))
    wait_for(lambda: controller_status(client)[-1]["reference_m"] == "1.2", 30, "the client's setpoint as reference")
    assert controller_status(client)[-1]["reference_source"] == "setpoint"
    assert client.set_parameters({f"{NS}/controller.mode": "lmpc"}) == {f"{NS}/controller.mode": "lmpc"}
    wait_for(lambda: controller_status(client)[-1]["mode"] == "lmpc", 30, "the controller in lmpc")

    table = []

    def refused(what, action, text):
        before = len(client.statuses())
        action()
        status = wait_status(client, before, text)
        table.append((what, status))

    wrong = client.advertise(f"{NS}/setpoint", "std_msgs/msg/String")
    unknown = client.advertise(f"{NS}/foo", "std_msgs/msg/Float64")
    refused("invalid JSON", lambda: client.send("{not json"), "Invalid message")
    refused("unknown channel: advertise", lambda: client.advertise(f"{NS}/bar", "std_msgs/msg/Float64"),
            "refused client channel '/tank/bar'")
    refused("unknown channel: message", lambda: client.publish(unknown, float64(0.5)), "not advertised")
    refused("wrong schema: advertise", lambda: client.advertise(f"{NS}/setpoint", "std_msgs/msg/Int32"),
            "schema 'std_msgs/msg/Int32'")
    refused("wrong schema: message", lambda: client.publish(wrong, float64(0.5)), "not advertised")
    refused("NaN setpoint", lambda: client.publish(setpoint, float64(math.nan)), "refused setpoint nan")
    refused("out-of-range setpoint", lambda: client.publish(setpoint, float64(5.0)), "refused setpoint 5.0")
    refused("not a CDR Float64", lambda: client.publish(setpoint, b"\x00\x01"), "/tank/setpoint")
    refused("mode bogus", lambda: client.set_parameters({f"{NS}/controller.mode": "bogus"}),
            "mode must be one of nmpc, lmpc, ltv, manual, got 'bogus'")
    refused("manual_flow out of the valve", lambda: client.set_parameters({f"{NS}/controller.manual_flow": 0.5}),
            "manual_flow must be a finite number in [0.0, 0.1]")
    refused("10 MB message", lambda: client.publish(setpoint, bytes(10 * 1024 * 1024)), "10485760 bytes")
    samples_before_flood = len(controller_status(client))
    received_before = int(controller_status(client)[-1].get("references_received", "0") or 0)

    def flood():
        start = time.monotonic()
        for i in range(10_000):  # 10 000 messages a second, the setpoint in force (1.2 m)
            client.publish(setpoint, float64(1.2))
            delay = start + (i + 1) / 10_000 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    refused("flood of 10 000 messages a second", flood, "beyond 10 a second")
    # nothing changed: the reference and the mode are the client's first ones, the loop went on
    wait_for(lambda: len(controller_status(client)) >= samples_before_flood + 3, 30, "3 samples after the flood")
    last = controller_status(client)[-1]
    assert (last["reference_m"], last["mode"]) == ("1.2", "lmpc"), last
    assert client.get_parameters([f"{NS}/controller.mode", f"{NS}/controller.manual_flow"]) == {
        f"{NS}/controller.mode": "lmpc", f"{NS}/controller.manual_flow": 0.0}
    assert run.alive() and not client.closed
    print("bad client input | status message")
    for what, status in table:
        print(f"{what} | {status[:160]}")
    print(f"references the controller counted before the flood: {received_before}; the flood may pass "
          f"{BURST:g} + {RATE:g}/s")


def test_control_refused_without_allow_control(ros_env, tmp_path):
    with accelerated_run(ros_env, tmp_path, ["/diagnostics"]) as (_, client, _):
        (info,) = client.ops("serverInfo")
        assert not {"clientPublish", "parameters"} & set(info["capabilities"]), info
        reference = controller_status(client)[-1]["reference_m"]
        before = len(client.statuses())
        channel = client.advertise(f"{NS}/setpoint", "std_msgs/msg/Float64")
        client.publish(channel, float64(1.2))
        client.send({"op": "setParameters", "parameters": [{"name": f"{NS}/controller.mode", "value": "lmpc"}],
                     "id": "x"})
        wait_for(lambda: len(client.statuses()) - before >= 2, 10, "two refusals")
        print("without --allow-control:", client.statuses()[before:])
        since = len(client.decoded("/diagnostics"))
        wait_for(lambda: len(controller_status(client, since)) >= 3, 30, "3 more samples")
        last = controller_status(client)[-1]
        assert (last["reference_m"], last["mode"]) == (reference, "nmpc"), last


def _thread_policies(pid: int) -> dict[int, int]:
    """tid -> scheduling policy of every thread of process ``pid``."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = os.sched_getscheduler(int(tid))
        except ProcessLookupError:  # a thread that ended meanwhile
            pass
    return out


def test_the_view_yields_to_the_loop(ros_env, tmp_path):
    """``run --live``: every thread of the live child (rclpy's, Fast DDS's, the SDK's, counted
    once a client is connected and subscribed) runs under SCHED_IDLE, the loop's nodes under the
    policy the run was started with."""
    with accelerated_run(ros_env, tmp_path, TOPICS) as (run, _, _):
        children = {" ".join(p.cmdline()): p.pid for p in psutil.Process(run.pid).children(recursive=True)}
        (live,) = [pid for cmd, pid in children.items() if "tank_bringup_scripts.live" in cmd]
        (controller,) = [pid for cmd, pid in children.items() if "tank_mpc.controller_node" in cmd]
        policies = _thread_policies(live)
        assert len(policies) >= 5 and set(policies.values()) == {os.SCHED_IDLE}, policies
        assert set(_thread_policies(controller).values()) == {os.sched_getscheduler(0)}
        print(f"live: {len(policies)} threads, all SCHED_IDLE")


#: A fleet's view: the live process bridges FLEET_TANKS tanks (11 subscriptions each), and the
#: messages come one at a time, spread, as a fleet's samples do; its CPU per message must stay
#: below CPU_PER_MESSAGE [s] (rclpy's SingleThreadedExecutor rebuilt its wait set of every
#: subscription at each one: 20.8 ms a message here; the EventsExecutor: 0.65 ms, most of it
#: Fast DDS's upkeep of 1100 reliable readers).
FLEET_TANKS, FLEET_MESSAGES, FLEET_RATE, CPU_PER_MESSAGE = 100, 200, 50.0, 3e-3


@contextlib.contextmanager
def live_alone(env, tmp_path, namespaces: list[str], topics: list[str], *ros_args: str):
    """The live node alone, bridging ``namespaces`` (``ros_args`` after ``--ros-args``), a client
    subscribed to ``topics`` and a probe; the node must still run at the end."""
    port = free_port()
    live = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.live", "--namespace", *namespaces, "--port",
                        str(port), *(["--ros-args", *ros_args] if ros_args else [])], env, tmp_path / "live.log")
    probe = client = None
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=90)
        client.wait_channels(topics, timeout=60)
        client.subscribe(topics)
        probe = Probe(env)
        yield live, client, probe
        assert live.alive()
    finally:
        if probe is not None:
            probe.close()
        if client is not None:
            client.close()
        live.stop()


def test_a_fleet_view_costs_little_cpu_per_message(ros_env, tmp_path):
    """A 100-tank view: sample data subscribed best effort, little CPU per message."""
    namespaces = [f"/tank{i}" for i in range(1, FLEET_TANKS + 1)]
    topics = [f"{ns}/level" for ns in namespaces[::10]]
    with live_alone(ros_env, tmp_path, namespaces, topics) as (live, client, probe):
        publishers = [probe.publisher(topic, Float64) for topic in topics]
        wait_for(lambda: all(p.get_subscription_count() >= 1 for p in publishers), 60, "the live node's subscriptions")
        # the view subscribes to sample data best effort (no heartbeats nor acknowledgements with the loop's
        # writers), to latched topics as their publishers offer them (on wall time from its node live_held)
        qos = {name: [i.qos_profile for i in probe.node.get_subscriptions_info_by_topic(f"{namespaces[0]}/{name}")
                      if i.node_name in ("live", "live_held")] for name in ("level", "setpoint")}
        assert [(q.reliability, q.durability) for q in qos["level"]] == [
            (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)], qos
        assert [(q.reliability, q.durability) for q in qos["setpoint"]] == [
            (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)], qos
        publishers[0].publish(Float64(data=-1.0))  # through: the client's subscription is in force
        wait_for(lambda: client.decoded(topics[0]), 30, "a first level through the server")
        process = psutil.Process(live.pid)
        before = process.cpu_times()
        for k in range(FLEET_MESSAGES):
            publishers[k % len(publishers)].publish(Float64(data=float(k)))
            time.sleep(1.0 / FLEET_RATE)  # the pace of a fleet's samples, not a wait for anything
        wait_for(lambda: sum(len(client.decoded(t)) for t in topics) >= FLEET_MESSAGES + 1, 30,
                 "every level through the server")
        after = process.cpu_times()
        cpu = (after.user + after.system) - (before.user + before.system)
    got = sorted(m.data for t in topics for _, m in client.decoded(t))
    assert got == [-1.0, *map(float, range(FLEET_MESSAGES))]
    print(f"{FLEET_TANKS} tanks bridged: {cpu / FLEET_MESSAGES * 1e3:.3f} ms of CPU per message")
    assert cpu / FLEET_MESSAGES < CPU_PER_MESSAGE


#: The wall-time forwarding test: samples of one tank at this pace [s], its flow FLOW_AFTER s after its
#: level (as a controller's comes a few ms after it), and the live node's sample time [s].
PACE, FLOW_AFTER, VIEW_SAMPLE_TIME, PACED_SAMPLES = 0.1, 0.03, 1.0, 20


def test_on_wall_time_a_sample_reaches_the_clients_after_its_flow(ros_env, tmp_path):
    """The view does nothing during a tank's sample: each level and estimate reaches a client only
    after the flow of its sample was published (at arrival it took a few ms: before the flow),
    every one of them, in order; a tank without flows and /diagnostics still come through."""
    topics = [f"{NS}/level", f"{NS}/state_estimate", f"{NS}/inlet_flow", "/quiet/level", "/diagnostics"]
    with live_alone(ros_env, tmp_path, [NS, "/quiet"], topics, "-p", f"sample_time:={VIEW_SAMPLE_TIME}") as (
            _, client, probe):
        level, estimate, flow, quiet, diagnostics = publishers = [
            probe.publisher(f"{NS}/level", Float64), probe.publisher(f"{NS}/state_estimate", JointState),
            probe.publisher(f"{NS}/inlet_flow", Float64), probe.publisher("/quiet/level", Float64),
            probe.publisher("/diagnostics", DiagnosticArray)]
        wait_for(lambda: all(p.get_subscription_count() >= 1 for p in publishers), 60, "the live node's subscriptions")
        flow.publish(Float64(data=-1.0))  # through: the client's subscriptions are in force
        wait_for(lambda: client.decoded(f"{NS}/inlet_flow"), 30, "a first flow through the server")
        flows_published = []
        for k in range(PACED_SAMPLES):
            level.publish(Float64(data=float(k)))
            estimate.publish(JointState(name=["h"], position=[float(k)]))
            time.sleep(FLOW_AFTER)  # the pace of a sample: its flow comes after its level, not a wait for anything
            flows_published.append(time.time())
            flow.publish(Float64(data=float(k)))
            time.sleep(PACE - FLOW_AFTER)
        quiet.publish(Float64(data=7.0))
        diagnostics.publish(DiagnosticArray(status=[DiagnosticStatus(name="probe", message="hello")]))
        wait_for(lambda: len(client.decoded(f"{NS}/level")) >= PACED_SAMPLES and client.decoded("/quiet/level")
                 and any(s.name == "probe" for _, m in client.decoded("/diagnostics") for s in m.status),
                 30, "every level, the quiet tank's level and the probe's status through the server")
    assert [m.data for _, m in client.decoded(f"{NS}/level")] == list(map(float, range(PACED_SAMPLES)))
    assert [list(m.position) for _, m in client.decoded(f"{NS}/state_estimate")] == [[float(k)] for k in
                                                                                    range(PACED_SAMPLES)]
    assert [m.data for _, m in client.decoded("/quiet/level")] == [7.0]
    for topic in (f"{NS}/level", f"{NS}/state_estimate"):
        early = [(k, round(flow_at - came, 4)) for k, (came, flow_at) in
                 enumerate(zip(client.arrivals(topic), flows_published)) if came < flow_at]
        assert not early, f"{topic}: (sample, s before its flow) of those that reached the client first: {early}"
    lags = [came - flow_at for came, flow_at in zip(client.arrivals(f"{NS}/level"), flows_published)]
    print(f"{PACED_SAMPLES} samples: each level reached the client {min(lags) * 1e3:.1f} to "
          f"{max(lags) * 1e3:.1f} ms after its flow was published")
