"""Isolation and security: the run script puts the stack in its own ROS domain with
localhost-only discovery, so a publisher in another domain never reaches the plant; the
nodes take ``--enclave``; with ROS 2 security enforced, a node without keys for its
enclave does not start (it fails closed).

A different host is simulated with a network namespace joined to this one by a veth pair
(needs root and iproute2): a publisher there, on the stack's domain with subnet discovery
and the stack's address as a static peer, must not reach the plant either.
"""
from __future__ import annotations

import os
import sys
import time

import psutil
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64

from support.limits import T_S
from support.netns import Hosts, cannot_make_netns
from support.probe import Probe
from support.processes import NodeProcess, start_node, stop_all, wait_for
from support.stacks import LockstepStack

pytestmark = pytest.mark.ros

INTRUDER_DOMAIN = 0  # outside the tests' domains (1..100): the intruder disturbs no other test


def test_stack_environment_defaults(monkeypatch):
    from tank_bringup_scripts.run import DEFAULT_DOMAIN_ID, build_parser, stack_environment

    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    args = build_parser().parse_args([])
    assert args.network_discovery is False  # localhost only unless asked
    env = stack_environment(args.domain_id, not args.network_discovery)
    assert env["ROS_DOMAIN_ID"] == str(DEFAULT_DOMAIN_ID) and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    monkeypatch.setenv("ROS_DOMAIN_ID", "17")
    assert stack_environment(None, True)["ROS_DOMAIN_ID"] == "17"  # the environment's domain ...
    assert stack_environment(33, True)["ROS_DOMAIN_ID"] == "33"  # ... unless --domain-id
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    assert stack_environment(33, False)["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"  # --network-discovery


def _run(env, tmp_path) -> NodeProcess:
    """The run script with the discovery range left to it (removed from its environment)."""
    env = {k: v for k, v in env.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    return NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--duration", "4000", "--quiet",
                        "--domain-id", env["ROS_DOMAIN_ID"]], env, tmp_path / "run.log")


def _check_untouched(inside: Probe) -> None:
    """In the stack's domain: only the controller publishes inlet_flow, and the flow the plant
    applies from each sample on is the controller's command of that sample (lockstep),
    nothing else (matched on the sample times of both nodes' /diagnostics)."""
    publishers = {i.node_name for i in inside.node.get_publishers_info_by_topic("/tank/inlet_flow")}
    assert publishers <= {"controller", "same_domain_control"}, publishers
    plant = {round(float(s["sim_time_s"]) / T_S): float(s["inlet_flow_m3s"]) for s in inside.statuses("/tank/plant")}
    commands = {round(float(s["t_s"]) / T_S): float(s["inlet_flow_m3s"])
                for s in inside.statuses("/tank/controller") if "t_s" in s}
    samples = [k for k in commands if k + 1 in plant]
    assert len(samples) > 20, (len(plant), len(commands))
    mismatched = [(k, commands[k], plant[k + 1]) for k in samples if plant[k + 1] != commands[k]]
    assert not mismatched, mismatched[:5]


def test_publisher_in_another_domain_does_not_reach_the_plant(ros_env, tmp_path):
    run = _run(ros_env, tmp_path)
    inside = Probe(ros_env, name="observer")
    outside = Probe(ros_env, name="intruder", domain_id=INTRUDER_DOMAIN)
    try:
        inside.subscribe("/diagnostics", DiagnosticArray)
        inside.subscribe("/tank/applied_inlet_flow", Float64)
        wait_for(lambda: inside.count("/tank/applied_inlet_flow") > 10 or not run.alive(), 120, "the run")
        assert run.alive(), run.output()[-2000:]
        for child in psutil.Process(run.pid).children(recursive=True):
            environ = child.environ()
            assert environ["ROS_DOMAIN_ID"] == ros_env["ROS_DOMAIN_ID"], child.cmdline()
            assert environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST", child.cmdline()
        # positive control: a publisher in the stack's domain is matched by the plant at once
        control = Probe(ros_env, name="same_domain_control")
        try:
            pub = control.publisher("/tank/inlet_flow", Float64)
            wait_for(lambda: pub.get_subscription_count() > 0, 20, "the plant to match a same-domain publisher")
        finally:
            control.close()
        # the intruder: same topics, another domain
        intruder = outside.publisher("/tank/inlet_flow", Float64)
        outside.subscribe("/tank/true_level", Float64)
        since = time.monotonic()
        while time.monotonic() - since < 3.0:  # a fixed period: asserting that nothing happens
            intruder.publish(Float64(data=0.0))
            assert intruder.get_subscription_count() == 0
            time.sleep(0.05)
        assert outside.count("/tank/true_level") == 0
        assert outside.node.get_subscriptions_info_by_topic("/tank/inlet_flow") == []
        _check_untouched(inside)
    finally:
        outside.close()
        inside.close()
        run.stop()


def test_nodes_accept_an_enclave(ros_env, tmp_path):
    """Every node started with ``--ros-args --enclave /tank/<node>`` (security not enabled):
    the stack runs as without."""
    stack = LockstepStack(ros_env, tmp_path, levels=[0.8], enclaves=True)
    try:
        stack.wait_samples(30)
        assert all(p.alive() for p in stack.processes.values())
        assert all(s["status"] == "optimal" for s in stack.controller_samples())
    finally:
        stack.close()
    recorder_env = dict(ros_env)
    recorder = start_node("recorder", recorder_env, tmp_path, {"bag": str(tmp_path / "bag")},
                          extra=["--enclave", "/tank/recorder"])
    try:
        probe = Probe(ros_env)
        try:
            wait_for(lambda: "/tank/recorder" in {f"{ns.rstrip('/')}/{n}" for n, ns in
                                                  probe.node.get_node_names_and_namespaces()}, 30, "the recorder")
        finally:
            probe.close()
        assert recorder.alive()
    finally:
        stop_all([recorder])
    assert (tmp_path / "bag" / "metadata.yaml").is_file()


@pytest.mark.parametrize("node", ["plant", "controller"])
def test_enforced_security_without_keys_fails_closed(ros_env, tmp_path, node):
    keystore = tmp_path / "keystore"
    keystore.mkdir()
    env = dict(ros_env, ROS_SECURITY_ENABLE="true", ROS_SECURITY_STRATEGY="Enforce",
               ROS_SECURITY_KEYSTORE=str(keystore))
    process = start_node(node, env, tmp_path, extra=["--enclave", f"/tank/{node}"])
    try:
        code = process.wait(30)
    finally:
        process.stop()
    assert code != 0
    assert f"enclaves/tank/{node}" in process.output()


# -- another host: a network namespace -----------------------------------------------------------

NETNS = f"tankrel{os.getpid() % 10000}"
SUBNET = "10.213.{}.{}"


INTRUDER = r"""
import sys, time
import rclpy
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64
from tank_plant.ros.names import DATA_QOS
rclpy.init()
node = Node("remote_intruder")
pub = node.create_publisher(Float64, "/tank/inlet_flow", DATA_QOS)
got = []
node.create_subscription(Float64, "/tank/true_level", lambda m: got.append(m.data), DATA_QOS)
matched = 0
end = time.monotonic() + float(sys.argv[1])
while time.monotonic() < end:
    pub.publish(Float64(data=0.0))
    matched = max(matched, pub.get_subscription_count())
    rclpy.spin_once(node, timeout_sec=0.05)
print(f"intruder matched={matched} received={len(got)}", flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""


@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
def test_publisher_on_another_host_does_not_reach_the_plant(ros_env, tmp_path):
    """The 'other host' is a network namespace with a veth link to this one (10.213.x.2 <->
    10.213.x.1); there, on the stack's domain, with subnet discovery and this side as a static
    peer, a publisher of /tank/inlet_flow finds no subscriber and receives nothing. Control: a
    listener on this side with subnet discovery does see the remote intruder's graph."""
    x = os.getpid() % 200 + 20
    here, there = SUBNET.format(x, 1), SUBNET.format(x, 2)
    with Hosts() as hosts:
        hosts.host(NETNS, f"vr{os.getpid() % 100000}", there, here=here)
        stack = LockstepStack(ros_env, tmp_path, levels=[0.8])
        try:
            stack.wait_samples(10)
            remote_env = {k: v for k, v in ros_env.items()}
            remote_env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_STATIC_PEERS=here)
            remote = NodeProcess([*hosts.exec_prefix(NETNS), sys.executable, "-c", INTRUDER, "4"], remote_env,
                                 tmp_path / "intruder.log", capture=True)
            # control: a subnet-discovery participant on this side sees the intruder
            control_env = dict(ros_env, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_STATIC_PEERS=there)
            control = NodeProcess([sys.executable, "-c", _CONTROL, "4"], control_env, tmp_path / "control.log",
                                  capture=True)
            assert remote.wait(30) == 0, remote.output()[-2000:]
            assert control.wait(30) == 0, control.output()[-2000:]
            line = next(x for x in remote.lines if x.startswith("intruder"))
            assert line == "intruder matched=0 received=0", line
            assert "control sees remote_intruder" in control.lines, control.output()[-2000:]
            _check_untouched(stack.probe)
        finally:
            stack.close()


_CONTROL = r"""
import sys, time
import rclpy
from rclpy.node import Node
rclpy.init()
node = Node("control_listener")
end = time.monotonic() + float(sys.argv[1])
seen = False
while time.monotonic() < end and not seen:
    seen = "remote_intruder" in node.get_node_names()
    rclpy.spin_once(node, timeout_sec=0.1)
print("control sees remote_intruder" if seen else "control sees nothing", flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""
