"""Isolation and security: the run script puts the stack in its own ROS domain on this host
only, so a publisher in another domain never reaches the plant; the nodes take ``--enclave``;
with ROS 2 security enforced, a node without keys for its enclave does not start (it fails closed).

Another host is simulated by a network namespace with a /dev/shm of its own, joined to this one
by a veth pair (needs root and iproute2): an intruder there, on the stack's domain with subnet
discovery and this host's address as its static peer, matches no endpoint of a stack that the
run script started with its defaults, in either direction, whether it started before the stack
or after; it does match a stack started with ``--network-discovery`` (the control).
"""
from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from xml.etree import ElementTree

import psutil
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64

from support.limits import T_S
from support.netns import Hosts, cannot_make_netns
from support.probe import Probe
from support.processes import NodeProcess, network_environment, ros_environment, start_node, stop_all, wait_for
from support.stacks import LockstepStack
from tank_bringup_scripts.discovery import discovery_environment

pytestmark = pytest.mark.ros

INTRUDER_DOMAIN = 0  # outside the tests' domains (1..100): the intruder disturbs no other test


def test_stack_environment_defaults(monkeypatch):
    from tank_bringup_scripts.discovery import LOCALHOST_PROFILE, NETWORK_PROFILE
    from tank_bringup_scripts.run import DEFAULT_DOMAIN_ID, build_parser, stack_environment

    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)
    args = build_parser().parse_args([])
    assert args.network_discovery is False  # localhost only unless asked
    env = stack_environment(args.domain_id, not args.network_discovery)
    assert env["ROS_DOMAIN_ID"] == str(DEFAULT_DOMAIN_ID) and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
    assert Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).name == LOCALHOST_PROFILE
    monkeypatch.setenv("ROS_DOMAIN_ID", "17")
    assert stack_environment(None, True)["ROS_DOMAIN_ID"] == "17"  # the environment's domain ...
    assert stack_environment(33, True)["ROS_DOMAIN_ID"] == "33"  # ... unless --domain-id
    # an exported range or profile changes neither mode
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(Path(env["FASTRTPS_DEFAULT_PROFILES_FILE"])))
    network = stack_environment(33, False)  # --network-discovery
    assert network["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert Path(network["FASTRTPS_DEFAULT_PROFILES_FILE"]).name == NETWORK_PROFILE
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "SUBNET")
    monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", network["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert stack_environment(33, True) == env | {"ROS_DOMAIN_ID": "33"}


def test_both_profiles_have_the_same_discovery_and_writer_settings():
    """The network profile is the default one without its transports and locators: the same
    announcements, the same writer profiles."""
    from tank_bringup_scripts.discovery import LOCALHOST_PROFILE, NETWORK_PROFILE
    from tank_plant.params import package_config

    def settings(name: str) -> list[str]:
        root = ElementTree.parse(package_config("tank_bringup_scripts", name)).getroot()
        ns = {"p": root.tag[1:].split("}")[0]}
        rtps = root.find("p:participant/p:rtps", ns)
        return [ElementTree.tostring(e, encoding="unicode").replace(" ", "").replace("\n", "")
                for e in [rtps.find("p:builtin/p:discovery_config", ns), *root.findall("p:data_writer", ns)]]

    def tags(name: str) -> set[str]:
        return {e.tag.split("}")[1] for e in ElementTree.parse(package_config("tank_bringup_scripts", name)).iter()}

    transport = {"transport_descriptors", "interfaceWhiteList", "userTransports", "useBuiltinTransports",
                 "metatrafficUnicastLocatorList", "initialPeersList"}
    assert settings(LOCALHOST_PROFILE) == settings(NETWORK_PROFILE)
    assert len(settings(NETWORK_PROFILE)) == 3
    assert transport <= tags(LOCALHOST_PROFILE)
    assert not transport & tags(NETWORK_PROFILE)  # Fast DDS's own transports on every interface


def _run(env, tmp_path, *options: str) -> NodeProcess:
    """The run script (lockstep, unless ``options`` say otherwise) with the discovery range and
    profile left to it (removed from its environment), until stopped."""
    env = {k: v for k, v in env.items() if k not in discovery_environment(network=False)}
    return NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--duration", "1000000", "--quiet",
                        "--domain-id", env["ROS_DOMAIN_ID"], *options], env, tmp_path / "run.log")


def _check_untouched(inside: Probe) -> None:
    """In the stack's domain: only the controller publishes inlet_flow, and the flow the plant
    applies from each sample on is the controller's command of that sample (in lockstep; at
    ATTACK_RATE, the command reaches the plant within T_s / ATTACK_RATE), nothing else
    (matched on the sample times of both nodes' /diagnostics)."""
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
            for variable, value in discovery_environment(network=False).items():
                assert environ[variable] == value, child.cmdline()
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


# -- another host: a network namespace with a /dev/shm of its own ----------------------------------

SUBNET = "10.213.{}.{}"
#: Wall seconds each intruder lives at least; the intruder started before its stack also lives
#: this long once the stack applies flows.
INTRUDER_LIFE = 20.0
#: Wall seconds allowed for a stack to start and apply its first flows.
STACK_START = 120.0
#: Wall seconds between two looks at the graph of a stack's domain while an intruder lives.
GRAPH_POLL = 0.25
#: The attacked stacks run accelerated at this real-time factor (T_s / ATTACK_RATE = 0.4 s a
#: sample): the attack is a wall-clock window, and three lockstep stacks running flat out
#: through it took 55 CPU-s in 48 s from the sessions beside it.
ATTACK_RATE = 5.0

INTRUDER = r"""
import signal, time
import rclpy
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import Float64
from tank_plant.ros.names import DATA_QOS
stop = []
signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = Node("remote_intruder")
pub = node.create_publisher(Float64, "/tank/inlet_flow", DATA_QOS)
got = []
sub = node.create_subscription(Float64, "/tank/true_level", lambda m: got.append(m.data), DATA_QOS)
matched = publishers = 0
nodes = set()
print("intruder ready", flush=True)
due = time.monotonic()
while not stop:
    if time.monotonic() >= due:  # the valve closed, 20 times a second
        pub.publish(Float64(data=0.0))
        due += 0.05
    matched, publishers = max(matched, pub.get_subscription_count()), max(publishers, sub.get_publisher_count())
    nodes.update(node.get_node_names())
    if matched and publishers and got and "reached" not in nodes:
        nodes.add("reached")
        print("intruder reached the stack", flush=True)
    rclpy.spin_once(node, timeout_sec=0.02)
nodes -= {"reached", "remote_intruder"}
print(f"intruder matched={matched} publishers={publishers} received={len(got)} nodes={','.join(sorted(nodes))}",
      flush=True)
node.destroy_node()
rclpy.try_shutdown()
"""


class Attack:
    """In a ROS domain of its own: the run script (lockstep, until stopped) with its defaults or
    ``--network-discovery``, the test's observer in the stack's domain, and an intruder on the
    other host: default Fast DDS, subnet discovery, this host's address as its static peer."""

    def __init__(self, logdir: Path, netns: str, here: str, network: bool) -> None:
        self.logdir, self.netns, self.network = logdir, netns, network
        logdir.mkdir(parents=True, exist_ok=True)
        self.env = ros_environment()
        self.intruder_env = {k: v for k, v in network_environment(self.env, [here]).items()
                             if k not in ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")}
        self.run: NodeProcess | None = None
        self.inside: Probe | None = None
        self.intruder: NodeProcess | None = None
        self.intruder_start = self.flowing_since = None
        self.seen_nodes: set[str] = set()  # every node name the observer's graph ever held
        self.inlet_publishers: set[str] = set()  # the nodes of every publisher of /tank/inlet_flow it saw
        self.true_level_subscribers: set[str] = set()
        self.addresses: set[str] = set()  # the local addresses of the stack's sockets

    def start_intruder(self) -> None:
        self.intruder = NodeProcess([*Hosts.exec_prefix(self.netns, own_shm=True), sys.executable, "-c", INTRUDER],
                                    self.intruder_env, self.logdir / "intruder.log", capture=True)
        wait_for(lambda: "intruder ready" in self.intruder.lines or not self.intruder.alive(), 60, "the intruder")
        assert self.intruder.alive(), self.intruder.output()[-2000:]
        self.intruder_start = time.monotonic()

    def start_stack(self) -> None:
        self.run = _run(self.env, self.logdir, "--clock", "accelerated", "--rate", f"{ATTACK_RATE:g}",
                        *(["--network-discovery"] if self.network else []))
        self.inside = Probe(self.env, name="observer")
        self.inside.subscribe("/diagnostics", DiagnosticArray)
        self.inside.subscribe("/tank/applied_inlet_flow", Float64)

    def flowing(self) -> bool:
        assert self.run.alive(), self.run.output()[-3000:]
        if self.flowing_since is None and self.inside.count("/tank/applied_inlet_flow") > 10:
            self.flowing_since = time.monotonic()
            stack = [psutil.Process(self.run.pid), *psutil.Process(self.run.pid).children(recursive=True)]
            self.addresses = {c.laddr.ip for p in stack for c in p.net_connections(kind="inet")}
        return self.flowing_since is not None

    def look(self) -> None:
        """Note what the observer's graph holds now."""
        node = self.inside.node
        self.seen_nodes.update(node.get_node_names())
        self.inlet_publishers.update(i.node_name for i in node.get_publishers_info_by_topic("/tank/inlet_flow"))
        self.true_level_subscribers.update(
            i.node_name for i in node.get_subscriptions_info_by_topic("/tank/true_level"))

    def reached(self) -> bool:
        return "intruder reached the stack" in self.intruder.lines

    def stop_intruder(self) -> dict[str, str]:
        self.intruder.signal(signal.SIGTERM)
        assert self.intruder.wait(30) == 0, self.intruder.output()[-2000:]
        self.intruder_life = time.monotonic() - self.intruder_start
        line = next(x for x in self.intruder.lines if x.startswith("intruder matched"))
        self.summary = dict(field.split("=") for field in line.split()[1:])
        return self.summary

    def close(self) -> None:
        stop_all([p for p in (self.intruder, self.run) if p is not None])
        if self.inside is not None:
            self.inside.close()


@pytest.fixture(scope="module")
def attacks(tmp_path_factory):
    """Three attacks side by side, each in its own domain, the intruders on one other host:
    "before" (the intruder up before the stack starts, living on INTRUDER_LIFE s once the stack
    applies flows), "after" (started once the stack applies flows, INTRUDER_LIFE s) and the
    control "network" (the stack with --network-discovery, the intruder started as in "after",
    stopped once it reached the stack). While an intruder lives the observer notes the graph."""
    base = tmp_path_factory.mktemp("attacks")
    x = os.getpid() % 200 + 20
    here, there = SUBNET.format(x, 1), SUBNET.format(x, 2)
    netns = f"tankiso{os.getpid() % 10000}"
    with Hosts() as hosts:
        hosts.host(netns, f"vi{os.getpid() % 100000}", there, here=here)
        runs = {name: Attack(base / name, netns, here, network=name == "network") for name in ("before", "after", "network")}
        try:
            runs["before"].start_intruder()
            for attack in runs.values():
                attack.start_stack()
            deadline = time.monotonic() + STACK_START
            while not all(a.flowing() for a in runs.values()):
                assert time.monotonic() < deadline, f"timed out after {STACK_START} s waiting for the stacks' flows"
                time.sleep(0.05)
            for name in ("after", "network"):
                runs[name].start_intruder()

            def done(a: Attack) -> bool:
                if a.network:
                    return a.reached()
                lived = time.monotonic() - a.intruder_start >= INTRUDER_LIFE
                return lived and time.monotonic() - a.flowing_since >= INTRUDER_LIFE

            living = dict(runs)
            while living:
                for name, attack in list(living.items()):
                    assert attack.run.alive(), attack.run.output()[-3000:]
                    if not attack.network:
                        attack.look()
                    if done(attack) or time.monotonic() - attack.intruder_start > 3 * INTRUDER_LIFE:
                        attack.stop_intruder()
                        del living[name]
                time.sleep(GRAPH_POLL)  # a fixed period: asserting that nothing happens
            yield runs
        finally:
            for attack in runs.values():
                attack.close()


@pytest.mark.realtime
@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
@pytest.mark.parametrize("case", ["before", "after"])
def test_intruder_on_another_host_matches_nothing_of_the_stack(attacks, case):
    """The run script with its defaults: an intruder on another host, started before the stack
    or after it, living INTRUDER_LIFE s beside it, matches no endpoint of the stack in either
    direction (its publisher has no subscription, its subscription no publisher, its graph holds
    no node of the stack, the observer's graph never holds the intruder), the stack's sockets
    bind 127.0.0.1 only, and the plant applies exactly the controller's commands."""
    attack = attacks[case]
    assert attack.intruder_life >= INTRUDER_LIFE
    assert attack.summary == {"matched": "0", "publishers": "0", "received": "0", "nodes": ""}, attack.summary
    assert "remote_intruder" not in attack.seen_nodes | attack.true_level_subscribers, attack.seen_nodes
    assert attack.inlet_publishers == {"controller"}, attack.inlet_publishers
    assert {"plant", "controller"} <= attack.seen_nodes, attack.seen_nodes  # the observer did see the stack
    assert attack.addresses == {"127.0.0.1"}, attack.addresses
    _check_untouched(attack.inside)


@pytest.mark.realtime
@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
def test_same_intruder_reaches_a_stack_with_network_discovery(attacks):
    """The control: the same intruder does reach a stack started with --network-discovery, both
    ways (the plant's subscription matched its publisher, it received the plant's true level),
    and sees the plant's node; the stack listens on the other interfaces too."""
    attack = attacks["network"]
    assert attack.reached(), attack.intruder.output()[-2000:]
    assert int(attack.summary["matched"]) >= 1 and int(attack.summary["publishers"]) >= 1, attack.summary
    assert int(attack.summary["received"]) > 0, attack.summary
    assert "plant" in attack.summary["nodes"].split(","), attack.summary  # stopped at once: maybe not every node yet
    assert attack.addresses - {"127.0.0.1"}, attack.addresses  # it listens on the other interfaces too
