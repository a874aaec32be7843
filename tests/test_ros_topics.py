"""The stack's topics as a separate subscriber process sees them (like ``ros2 topic echo``):
types from the graph, units and plausibility, one command per 2 s of the node clock,
namespaces without cross-talk, and a controller started with ``--enclave``."""
from __future__ import annotations

import math

import pytest

from rclpy.expand_topic_name import expand_topic_name

from support.limits import H_MAX, MPC, Q_MAX, Q_MIN, T_S
from support.probe import Probe
from support.processes import Echo, start_node, stop_all, wait_for
from support.stacks import STACK_NODES as NODES
from support.stacks import start_stack
from tank_bringup_scripts.scenario import paper_scenario
from tank_plant.ros.names import STACK_TOPICS

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning")]

RATE = 10.0  # accelerated plant: sim seconds per wall second (the default)
CLOCK_STEP = 0.1
TYPES = {name: type_name for name, type_name, _ in STACK_TOPICS}
ESTIMATE_NAMES = ["nonlinear.level", "nonlinear.disturbance", "linear.level", "linear.disturbance", "applied_inlet_flow"]


def check_alive(processes):
    for p in processes:
        assert p.alive(), f"{p.argv[2]} died ({p.process.returncode}):\n{p.output()[-3000:]}"


def values(record):
    """The key/values of a DiagnosticArray record, per status name."""
    return {s["name"]: {kv["key"]: kv["value"] for kv in s["values"]} for s in record["data"]["status"]}


@pytest.mark.realtime
def test_topics_types_units_and_sample_clock(ros_env, tmp_path, stop_at_teardown):
    topics = [expand_topic_name(t, "probe", "/tank") for t in TYPES if not t.startswith("/")] + ["/diagnostics", "/clock"]
    topics.remove("/tank/setpoint")  # the paper reference is a trajectory: no setpoint publisher
    echo = Echo(topics, ros_env, tmp_path / "echo.log", use_sim_time=True)
    stop_at_teardown.append(echo)
    wait_for(echo.ready, 30, "the echo")

    def connected(processes):
        def ready():
            check_alive(processes)
            return all(echo.matched(f"/tank/{t}") for t in ("inlet_flow", "state_estimate", "reference_trajectory"))
        wait_for(ready, 60, "the controller, estimator and reference publisher")
    # the accelerated plant does not wait for the others to discover it: hold the initial
    # (steady-state) flow until the first command instead of closing the valve after 6 s
    stack = start_stack(ros_env, tmp_path, rate=RATE, clock_step=CLOCK_STEP, before_plant=connected,
                        plant={"command_timeout": 1000.0, "lockstep.wait_for_subscribers": ["topic_echo"]})
    stop_at_teardown.extend(stack)
    try:

        def enough():
            check_alive(stack)
            return len(echo.messages("/tank/inlet_flow")) >= 16 and all(echo.messages(t) for t in topics)
        wait_for(enough, 90, "16 inlet flows and a message on every topic")
    finally:
        echo.stop()
        stop_all(stack)

    # types, as the graph shows them (the echo subscribed with the graph's type)
    for topic in topics:
        assert {r["type"] for r in echo.messages(topic)} == {TYPES[topic.split("/tank/")[-1]]}, topic

    def data(topic):
        return [r["data"] for r in echo.messages(topic)]

    for topic in ("level", "true_level", "level_estimate"):
        assert all(0.0 <= d["data"] <= H_MAX for d in data(f"/tank/{topic}")), topic
    for topic in ("inlet_flow", "applied_inlet_flow"):
        assert all(Q_MIN <= d["data"] <= Q_MAX for d in data(f"/tank/{topic}")), topic
    assert all(abs(d["data"]) <= Q_MAX for d in data("/tank/disturbance_estimate"))

    for msg in data("/tank/state_estimate"):
        assert msg["name"] in (ESTIMATE_NAMES, ESTIMATE_NAMES[:4])
        assert len(msg["position"]) == len(msg["name"])
        assert msg["velocity"] == [] and msg["effort"] == []
        est = dict(zip(msg["name"], msg["position"]))
        assert 0.0 <= est["nonlinear.level"] <= H_MAX and 0.0 <= est["linear.level"] <= H_MAX
        assert msg["header"]["stamp"]["sec"] < 10_000  # sim time, not the wall epoch
    assert data("/tank/state_estimate")[-1]["name"] == ESTIMATE_NAMES

    (trajectory,) = data("/tank/reference_trajectory")  # latched, published once
    assert trajectory["joint_names"] == ["level"]
    reference = paper_scenario().reference
    assert [p["positions"] for p in trajectory["points"]] == [[level] for level in reference.levels]
    assert [p["time_from_start"]["sec"] + p["time_from_start"]["nanosec"] * 1e-9 for p in trajectory["points"]] \
        == reference.times
    assert trajectory["header"]["stamp"] == {"sec": 0, "nanosec": 0}

    predictions = data("/tank/predicted_level")
    # empty only for a safe-input sample (no solve), which the start-up race can cause once
    assert sum(1 for msg in predictions if not msg["points"]) <= 2, [len(m["points"]) for m in predictions]
    for msg in predictions:
        assert msg["joint_names"] == ["level"]
        assert msg["points"] == [] or len(msg["points"]) == MPC.N + 1  # h_0..h_N
        assert [p["time_from_start"]["sec"] + p["time_from_start"]["nanosec"] * 1e-9 for p in msg["points"]] \
            == [k * T_S for k in range(len(msg["points"]))]
        assert all(len(p["positions"]) == 1 and -0.01 <= p["positions"][0] <= H_MAX + 0.01 for p in msg["points"])
    assert [d["data"] for d in data("/tank/controller_mode")] == ["nmpc"]

    names = set()
    for record in echo.messages("/diagnostics"):
        names |= set(values(record))
    assert {"/tank/plant", "/tank/estimator", "/tank/controller"} <= names

    clock = [d["clock"]["sec"] + d["clock"]["nanosec"] * 1e-9 for d in data("/clock")]
    assert all(b >= a for a, b in zip(clock, clock[1:]))
    # one command per sample on the node (sim) clock of the receiver: the k-th command arrives
    # in the k-th sample interval (late by the stack's latency, a few clock steps at RATE)
    for name, times in (("echo", [r["clock"] for r in echo.messages("/tank/inlet_flow")]),
                        ("controller", [float(values(r)["/tank/controller"]["t_s"]) for r in echo.messages("/diagnostics")
                                        if "t_s" in values(r).get("/tank/controller", {})])):
        # once the receiver has its sim time: the first commands can come before its first
        # /clock message (time 0 at any sim time), as the accelerated plant does not wait for
        # the other nodes to discover it
        times = [t for t in times if t > 0.0][1:]
        assert len(times) >= 8, (name, times)
        intervals = [math.floor(t / T_S + 1e-9) for t in times]
        late = [t - T_S * k for t, k in zip(times, intervals)]
        print(f"{name}: inlet_flow at sim times {times}; largest delay {max(late):.2f} s")
        assert intervals == list(range(intervals[0], intervals[0] + len(intervals))), (name, times)
        assert max(late) < 1.0, (name, times)

@pytest.mark.realtime
def test_namespaces_do_not_cross_talk(ros_env, tmp_path, stop_at_teardown):
    """A second tank in /tank2 (real-time plant, constant setpoint 0.8 m) in the same domain
    as /tank (accelerated plant, the paper's reference)."""
    topics = ["/tank/inlet_flow", "/tank2/inlet_flow", "/tank2/level", "/tank2/setpoint", "/diagnostics",
              "/tank/state_estimate", "/tank2/state_estimate",
              "/tank/setpoint:std_msgs/msg/Float64", "/tank2/reference_trajectory:trajectory_msgs/msg/JointTrajectory"]
    echo = Echo(topics, ros_env, tmp_path / "echo.log")
    stop_at_teardown.append(echo)
    wait_for(echo.ready, 30, "the echo")
    client = None

    def connected(ns):
        def wait(processes):
            def ready():
                check_alive(processes)
                return echo.matched(f"{ns}/inlet_flow") and echo.matched(f"{ns}/state_estimate")
            wait_for(ready, 60, f"the controller and estimator of {ns}")
        return wait
    stacks = []
    try:
        stacks += start_stack(ros_env, tmp_path, rate=RATE, clock_step=CLOCK_STEP, before_plant=connected("/tank"))
        stacks += start_stack(ros_env, tmp_path, namespace="/tank2", clock_mode="realtime",
                              plant={"initial_level": 0.8}, before_plant=connected("/tank2"),
                              reference={"scenario.reference_times": [0.0], "scenario.reference_levels": [0.8]})
        client = Probe(ros_env)

        def enough():
            check_alive(stacks)
            return len(echo.messages("/tank2/inlet_flow")) >= 3 and echo.messages("/tank2/setpoint")
        wait_for(enough, 90, "3 commands of /tank2")
        graph = {}

        def graph_complete():
            for topic in ("/tank/inlet_flow", "/tank2/inlet_flow", "/tank/level", "/tank2/level"):
                graph[topic] = ({(i.node_namespace, i.node_name) for i in client.node.get_publishers_info_by_topic(topic)},
                                {(i.node_namespace, i.node_name) for i in client.node.get_subscriptions_info_by_topic(topic)})
            return all(graph[t][0] and graph[t][1] for t in graph)
        wait_for(graph_complete, 20, "the graph of both tanks")
        nodes = set(client.node.get_node_names_and_namespaces())
    finally:
        if client is not None:
            client.close()
        echo.stop()
        stop_all(stacks)

    for ns in ("/tank", "/tank2"):
        assert {(n, ns) for n in NODES} <= nodes
        assert graph[f"{ns}/inlet_flow"][0] == {(ns, "controller")}
        assert (ns, "plant") in graph[f"{ns}/inlet_flow"][1]
        assert graph[f"{ns}/level"][0] == {(ns, "plant")}
        assert all(sub_ns == ns for sub_ns, _ in graph[f"{ns}/level"][1] - {("/", "topic_echo")})
    # each tank got its own reference and nothing from the other
    assert [r["data"]["data"] for r in echo.messages("/tank2/setpoint")] == [0.8]
    assert echo.messages("/tank/setpoint") == [] and echo.messages("/tank2/reference_trajectory") == []
    levels = [r["data"]["data"] for r in echo.messages("/tank2/level")]
    # near its own 0.8 m (the estimators start at h_L = 0.4 m: a small transient), not /tank's levels
    assert levels and all(abs(h - 0.8) < 0.05 for h in levels), levels
    refs = {"/tank/controller": set(), "/tank2/controller": set()}
    for record in echo.messages("/diagnostics"):
        for name, kv in values(record).items():
            if name in refs and "reference_m" in kv:
                refs[name].add(float(kv["reference_m"]))
    assert refs["/tank2/controller"] == {0.8}
    assert refs["/tank/controller"] and refs["/tank/controller"] <= set(paper_scenario().reference.levels)
    # /tank2 runs in real time (one command per 2 s), /tank at RATE times faster
    assert len(echo.messages("/tank/inlet_flow")) > 3 * len(echo.messages("/tank2/inlet_flow"))


def test_controller_with_enclave(ros_env, tmp_path, stop_at_teardown):
    """``--ros-args --enclave /tank/controller`` without security enabled: runs and publishes.
    Lockstep plant with stop_time 10 samples: exactly 10 samples, then the plant exits."""
    assert "ROS_SECURITY_ENABLE" not in ros_env or ros_env["ROS_SECURITY_ENABLE"] != "true"
    echo = Echo(["/tank/inlet_flow:std_msgs/msg/Float64", "/diagnostics:diagnostic_msgs/msg/DiagnosticArray"],
                ros_env, tmp_path / "echo.log", use_sim_time=True)
    stop_at_teardown.append(echo)
    wait_for(echo.ready, 30, "the echo")
    stack = []
    try:
        stack.append(start_node("controller", ros_env, tmp_path, {"use_sim_time": True},
                                extra=["--enclave", "/tank/controller"]))
        stack.append(start_node("estimator", ros_env, tmp_path, {"use_sim_time": True}))
        wait_for(lambda: echo.matched("/tank/inlet_flow") or not stack[0].alive(), 60, "the controller's publisher")
        check_alive(stack)
        plant = start_node("plant", ros_env, tmp_path,
                           {"clock_mode": "lockstep", "stop_time": 10 * T_S, "lockstep.autostart": True})
        stack.append(plant)
        assert plant.wait(60) == 0, plant.output()
        wait_for(lambda: len(echo.messages("/tank/inlet_flow")) >= 10, 10, "10 commands")
        check_alive(stack[:2])
    finally:
        echo.stop()
        stop_all(stack)
    assert f"stop_time reached at t = {10 * T_S} s after 10 samples" in plant.output()
    flows = echo.messages("/tank/inlet_flow")
    assert len(flows) == 10
    assert all(Q_MIN <= r["data"]["data"] <= Q_MAX for r in flows)
    samples = [values(r)["/tank/controller"] for r in echo.messages("/diagnostics")
               if "t_s" in values(r).get("/tank/controller", {})]
    assert [float(s["t_s"]) for s in samples] == [T_S * k for k in range(10)]
    log = stack[0].output().lower()
    assert "enclave" not in log and "security" not in log, stack[0].output()
