"""The TLS mode over three simulated hosts (network namespaces on a bridge, each with its own
/dev/shm): a fleet of TANKS tanks, the plants on one host, the estimators on another, the
controllers on the third, each host's fleet command with ``--keys`` and ``--peers``; WINDOW
seconds with every sample's flow on time (the fleet's own watcher, on the plants' host).

At the same time, intruder hosts on the same bridge try to reach the stack with the stack's
own design (stunnel + TCP on loopback), their tunnels not checking the stack at all, so that
only the stack's own checks stand in their way: with no certificate, a self-signed one, one
signed by another authority, an expired one signed by the stack's authority; and one with
plain UDP discovery pointed at the stack's hosts. Each publishes a value of its own on every
tank's inlet_flow and subscribes to every level: none may match anything, and no plant may
apply that value. A control intruder with a valid certificate must match (it publishes on
tanks that do not exist, so the fleet is not disturbed). A capture on the plants' link holds
no topic name in clear text; the same capture on the plain-UDP intruder's link does.
"""
from __future__ import annotations

import contextlib
import datetime
import json
import os
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from support.capture import Capture
from support.limits import Q_MAX, Q_MIN, T_S
from support.netns import Hosts, cannot_make_netns
from support.processes import SUPPORT, Echo, NodeProcess, network_environment, ros_environment, stop_all, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.realtime,
              pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")]

TANKS = 10
WINDOW = 60.0  # wall seconds of steady running judged by the fleet's watcher
WARMUP = 5.0
STARTUP = 120.0
HOSTS = {"plants": 1, "estimators": 2, "controllers": 3}
#: Intruder -> its address on the bridge; all publish INTRUDER_FLOW (within the valve's range).
INTRUDERS = {"no certificate": 11, "self-signed": 12, "other authority": 13, "expired": 14, "plain UDP": 15,
             "valid certificate (control)": 16}
CONTROL = "valid certificate (control)"
INTRUDER_FLOW = round(Q_MIN + 0.37 * (Q_MAX - Q_MIN), 6)
#: The control intruder's flows go to tanks that do not exist.
CONTROL_TANKS = (91, 100)
SUBNET = "10.215.{}.{}"
BRIDGE_ADDRESS = 254
STACK_PORT, PORT_STEP, INTRUDER_PORT = 17400, 100, 16000
MARKERS = (b"inlet_flow", b"rt/tank", b"RTPS")
INTRUDER_ANNOUNCEMENT = 4  # s between an intruder's announcements (_slower)
ECHO_SLOT = 7  # the plants host's test subscriber (slots 0, 1: the fleet's watcher and child)


def _in_host(hosts: Hosts, namespace: str) -> list[str]:
    """Run in ``namespace`` with a /dev/shm of its own."""
    return [*hosts.exec_prefix(namespace), "unshare", "--mount", "sh", "-c",
            'mount -t tmpfs tmpfs /dev/shm && exec "$@"', "sh"]


def _write_keys(base: Path, addresses: dict[str, str]) -> dict[str, Path]:
    """The stack's authority, a key directory per stack host, and the intruders' material."""
    from tank_bringup_scripts import keys

    authority = keys.new_authority()
    dirs = {}
    for name, address in addresses.items():
        key, cert = keys.issue_host_certificate(authority, name, [address])
        dirs[name] = base / name
        keys.write_key_directory(dirs[name], authority.certificate, key, cert)
    return dirs | {"authority": authority}


def _intruder_material(base: Path, authority, kind: str, address: str) -> Path:
    """The key directory of an intruder: what each kind of outsider can have."""
    from tank_bringup_scripts import keys

    directory = base / _slug(kind)
    name = f"intruder-{_slug(kind)}"
    if kind == "self-signed":
        key, cert = keys.self_signed_certificate(name, [address])
        ca = cert
    elif kind == "other authority":
        other = keys.new_authority("another CA")
        key, cert = keys.issue_host_certificate(other, name, [address])
        ca = other.certificate
    elif kind == "expired":
        start = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(days=30)
        key, cert = keys.issue_host_certificate(authority, name, [address], days=1, not_before=start)
        ca = authority.certificate
    else:  # the control, and "no certificate" (its files are not used)
        key, cert = keys.issue_host_certificate(authority, name, [address])
        ca = authority.certificate
    keys.write_key_directory(directory, ca, key, cert)
    return directory


def _slug(kind: str) -> str:
    return re.sub(r"\W+", "_", kind).strip("_")


def _intruder_tunnel(plan, directory: Path, kind: str, logdir: Path) -> Path:
    """stunnel's configuration of an intruder: the stack's own, with every check of the other
    end removed (an attacker does not care who answers), its client side only (it serves
    nothing), and for "no certificate" no certificate either."""
    from tank_bringup_scripts.secure_links import TunnelFiles, tunnel_configuration

    files = TunnelFiles(directory / "ca.pem", directory / "host.pem", directory / "host.key", logdir / "stunnel.log")
    dropped = ("verifyChain", "requireCert", "checkIP", "checkHost", "CAfile")
    if kind == "no certificate":
        dropped += ("cert ", "key ")
    blocks = [b for b in tunnel_configuration(plan, files).split("\n\n") if not b.startswith("[in")]  # clients only
    lines = [line for line in "\n\n".join(blocks).splitlines() if not line.startswith(dropped)]
    config = logdir / "stunnel.conf"
    config.write_text("\n".join(lines) + "\n")
    return config


def _slower(profile: str) -> str:
    """An intruder's profile announcing every INTRUDER_ANNOUNCEMENT s: each announcement is a
    TLS handshake with every slot of the stack, which the stack refuses at a cost; the
    attack is the same at any rate (a denial of service is not what these tests are about,
    see docs/security.md), and the five intruders at the stack's own rate took about 100
    handshakes a second from the plants' host."""
    from tank_bringup_scripts.secure_links import FASTDDS_NS

    ET.register_namespace("", FASTDDS_NS)
    root = ET.fromstring(profile)
    for lease in root.iter(f"{{{FASTDDS_NS}}}leaseAnnouncement"):
        lease.find(f"{{{FASTDDS_NS}}}sec").text = str(INTRUDER_ANNOUNCEMENT)
    return ET.tostring(root, encoding="unicode")


def _last_report(process: NodeProcess) -> dict:
    reports = [json.loads(line) for line in process.lines if line.startswith("{")]
    return reports[-1] if reports else {}


def _node_logs(process: NodeProcess) -> Path | None:
    found = re.findall(r"node logs: (\S+)", process.output())
    return Path(found[-1]) if found else None


class TLSFleet:
    """The three stack hosts, the intruder hosts, the captures, and what the tests judge."""

    def __init__(self, base: Path, hosts: Hosts) -> None:
        from tank_bringup_scripts.discovery import PROFILE_VARIABLE as DISCOVERY_PROFILE_VARIABLE
        from tank_bringup_scripts.secure_links import Host, Plan, participant_profile

        self.processes: list[NodeProcess] = []
        tag, x = os.getpid() % 10000, os.getpid() % 200 + 20
        bridge = f"tlb{tag}"
        here = SUBNET.format(x, BRIDGE_ADDRESS)
        hosts.bridge(bridge, here)
        self.addresses = {name: SUBNET.format(x, n) for name, n in HOSTS.items()}
        self.netns = {name: f"tanktls{tag}h{n}" for name, n in {**HOSTS, **INTRUDERS}.items()}
        self.veth = {name: f"tl{tag}h{n}" for name, n in {**HOSTS, **INTRUDERS}.items()}
        for name, n in {**HOSTS, **INTRUDERS}.items():
            hosts.host(self.netns[name], self.veth[name], SUBNET.format(x, n), bridge=bridge)
        env = ros_environment()
        self.domain = env["ROS_DOMAIN_ID"]
        material = _write_keys(base / "keys", self.addresses)
        ports = {name: STACK_PORT + PORT_STEP * (n - 1) for name, n in HOSTS.items()}
        stack_hosts = {name: Host(self.addresses[name], ports[name]) for name in HOSTS}
        self.report = base / "fleet.json"
        self.fleets: dict[str, NodeProcess] = {}
        # what the stack's hosts send over TCP (all the stack sends; their ICMP port-unreachable replies
        # quote the plain-UDP intruder's packets), on the plants' link; what that intruder sends, on its own
        self.captures = {"plants": Capture(self.veth["plants"] + "a", MARKERS, self.addresses.values(), tcp_only=True),
                         "plain UDP": Capture(self.veth["plain UDP"] + "a", MARKERS,
                                              [SUBNET.format(x, INTRUDERS["plain UDP"])])}
        for capture in self.captures.values():
            capture.__enter__()
        try:
            for name in HOSTS:
                peers = [f"{h.address}:{h.port}" for n, h in stack_hosts.items() if n != name]
                watch = (["--warmup", str(WARMUP), "--duration", str(WINDOW), "--json", str(self.report)]
                         if name == "plants" else ["--no-watch"])
                argv = [*_in_host(hosts, self.netns[name]), sys.executable, "-m", "tank_bringup_scripts.fleet",
                        "--tanks", str(TANKS), "--nodes", name, "--domain-id", self.domain,
                        "--timeout", str(STARTUP), *watch,
                        "--keys", str(material[name]), "--tls-port", str(ports[name]), "--peers", *peers]
                self.fleets[name] = self._start(argv, env, base / f"{name}.log")
            plants_plan = Plan(ports["plants"], tuple(h for n, h in stack_hosts.items() if n != "plants"))
            profile = base / "echo_profile.xml"
            profile.write_text(participant_profile(Path(env[DISCOVERY_PROFILE_VARIABLE]).read_text(), plants_plan,
                                                   ECHO_SLOT, int(self.domain)))
            echo_env = {k: v for k, v in env.items() if k != "FASTDDS_BUILTIN_TRANSPORTS"}
            echo_env.update({DISCOVERY_PROFILE_VARIABLE: str(profile), "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
            topics = [f"/tank{k}/{t}:std_msgs/msg/Float64" for k in range(1, TANKS + 1)
                      for t in ("inlet_flow", "applied_inlet_flow")]
            self.echo = Echo(topics, echo_env, base / "echo.log", prefix=_in_host(hosts, self.netns["plants"]))
            self.processes.append(self.echo)
            self.intruders = {kind: self._intruder(kind, SUBNET.format(x, n), i, stack_hosts, material["authority"],
                                                   env, hosts, base)
                              for i, (kind, n) in enumerate(INTRUDERS.items())}
        except BaseException:
            self.close()
            raise

    def _start(self, argv: list[str], env: dict[str, str], log: Path) -> NodeProcess:
        process = NodeProcess(argv, env, log, capture=True)
        self.processes.append(process)
        return process

    def _intruder(self, kind: str, address: str, index: int, stack_hosts, authority, env, hosts: Hosts,
                  base: Path) -> NodeProcess:
        from tank_bringup_scripts.discovery import PROFILE_VARIABLE as DISCOVERY_PROFILE_VARIABLE
        from tank_bringup_scripts.secure_links import Plan, participant_profile

        logdir = base / _slug(kind)
        logdir.mkdir(parents=True, exist_ok=True)
        levels, flows = (1, TANKS), CONTROL_TANKS if kind == CONTROL else (1, TANKS)
        argv = [*_in_host(hosts, self.netns[kind]), sys.executable, str(SUPPORT / "intruder.py"),
                f"{levels[0]}-{levels[1]}", f"{flows[0]}-{flows[1]}", str(INTRUDER_FLOW), "600"]
        if kind == "plain UDP":
            intruder_env = dict(network_environment(env, (h.address for h in stack_hosts.values())),
                                FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
            return self._start(argv, intruder_env, logdir / "intruder.log")
        plan = Plan(INTRUDER_PORT + PORT_STEP * index, tuple(stack_hosts.values()))
        directory = _intruder_material(base / "intruder_keys", authority, kind, address)
        config = _intruder_tunnel(plan, directory, kind, logdir)
        self._start([*hosts.exec_prefix(self.netns[kind]), "stunnel4", str(config)], env, logdir / "stunnel.out")
        profile = logdir / "profile.xml"
        profile.write_text(_slower(participant_profile(Path(env[DISCOVERY_PROFILE_VARIABLE]).read_text(), plan, 0,
                                                       int(self.domain))))
        intruder_env = {k: v for k, v in env.items() if k != "FASTDDS_BUILTIN_TRANSPORTS"}
        intruder_env.update({DISCOVERY_PROFILE_VARIABLE: str(profile), "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
        return self._start(argv, intruder_env, logdir / "intruder.log")

    def run(self) -> None:
        """Until the plants' fleet ends by itself (its window over), then stop everything."""
        wait_for(lambda: not self.fleets["plants"].alive() or not all(f.alive() for f in self.fleets.values()),
                 STARTUP + WARMUP + WINDOW + 60, "the plants' fleet to end its window", poll=0.5)
        self.code = self.fleets["plants"].wait(30)
        self.close()

    def close(self) -> None:
        stop_all(self.processes, timeout=15)
        for capture in self.captures.values():
            capture.close()

    def tunnel_logs(self) -> str:
        logs = [_node_logs(f) for f in self.fleets.values()]
        return "".join((d / "tls" / "stunnel.log").read_text(errors="replace") for d in logs
                       if d is not None and (d / "tls" / "stunnel.log").exists())


@pytest.fixture(scope="module")
def tls_fleet(tmp_path_factory):
    base = tmp_path_factory.mktemp("tls_fleet")
    with Hosts() as hosts, contextlib.ExitStack() as cleanup:
        fleet = TLSFleet(base, hosts)
        cleanup.callback(fleet.close)
        fleet.run()
        yield fleet


def test_tls_fleet_over_three_hosts(tls_fleet):
    """10 tanks over three hosts, every link between them TLS: WINDOW s with 0 missed samples."""
    plants = tls_fleet.fleets["plants"]
    assert tls_fleet.code == 0, plants.output()[-3000:]
    report = json.loads(tls_fleet.report.read_text())["runs"][0]
    assert report["tanks"] == TANKS
    assert report["missed_samples"] == 0, (report["missed_per_tank"], report["missed_at"])
    assert report["samples"] >= TANKS * int(WINDOW / T_S)
    assert report["latency_s"]["p99"] < T_S / 2
    print(f"TLS fleet of {TANKS} over 3 hosts: {report['missed_samples']} of {report['samples']} samples missed; "
          f"latency p50 {report['latency_s']['p50'] * 1e3:.1f} ms, p99 {report['latency_s']['p99'] * 1e3:.1f} ms")


@pytest.mark.parametrize("kind", [k for k in INTRUDERS if k != CONTROL])
def test_intruder_matches_nothing(tls_fleet, kind):
    """The intruder matched no endpoint of the stack, either way, and no plant applied its value."""
    report = _last_report(tls_fleet.intruders[kind])
    assert report, tls_fleet.intruders[kind].output()[-2000:]
    assert report["sent"] > 0
    assert (report["matched_subscriptions"], report["matched_publishers"], report["received"]) == (0, 0, 0), report
    flows = tls_fleet.echo.messages()
    assert len(flows) > TANKS * int(WINDOW / T_S), "the stack's own subscriber received the flows"
    touched = [m for m in flows if m["data"]["data"] == INTRUDER_FLOW]
    assert not touched, touched[:5]


def test_intruders_were_refused_by_the_stack(tls_fleet):
    """The stack's tunnels saw the intruders' connections and accepted no certificate but the
    stack's hosts' and the control's (the stack's authority signed it)."""
    logs = tls_fleet.tunnel_logs()
    accepted = set(re.findall(r"Certificate accepted at depth=0: (.*)", logs))
    assert accepted == {f"O=tank stack, CN={n}" for n in [*HOSTS, f"intruder-{_slug(CONTROL)}"]}, accepted
    for kind, n in INTRUDERS.items():
        if kind != "plain UDP":
            address = re.escape(SUBNET.format(os.getpid() % 200 + 20, n))
            assert re.search(rf"accepted connection from {address}:", logs), f"{kind}: never reached the stack"


def test_control_intruder_with_a_valid_certificate_matches(tls_fleet):
    """The same intruder with a certificate of the stack's authority does match (so the tests
    above can fail): it receives the levels."""
    report = _last_report(tls_fleet.intruders[CONTROL])
    assert report["matched_publishers"] > 0 and report["received"] > 0, report


def test_capture_holds_no_topic_name(tls_fleet):
    """On the plants' link, what the stack's hosts send: traffic, but no topic name and no RTPS
    header in clear text; what the plain-UDP intruder sends on its link (the network profile's
    discovery, which no stack host answers, so no endpoint and no topic name follows): RTPS in clear."""
    tls, udp = tls_fleet.captures["plants"], tls_fleet.captures["plain UDP"]
    assert tls.bytes > 100_000, tls.bytes
    assert tls.found == set(), tls.found
    assert b"RTPS" in udp.found, udp.found
