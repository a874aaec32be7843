"""The plan of the TLS mode (``--peers`` / ``--keys``): which ports each host uses, the Fast DDS
profile of each process, the configuration of the TLS tunnel (stunnel) of a host. Pure: no
process is started here (tank_bringup_scripts.tunnel does that).

Fast DDS 2.14's own TLS cannot authenticate the side that accepts a connection: it sets the
verify mode of an accepted socket only after the handshake, and never on its SSL context, so
the listening side asks for no client certificate and takes any peer (measured, and read in
TCPTransportInterface / TCPChannelResourceSecure). So the links are made like this instead:

* every node process is a Fast DDS participant with one transport, TCPv4 bound to 127.0.0.1
  (no UDP, no shared memory), listening on a port of its own, its *slot* on this host;
* a host with ``--tls-port P`` owns the ports [P, P + 2 * SLOTS): slot i's participant listens
  on 127.0.0.1:P + SLOTS + i, and stunnel serves TLS on P + i (all addresses) and passes each
  connection it accepted, once the peer's certificate checked out, to 127.0.0.1:P + SLOTS + i;
* for every peer host Q (``--peers Q:PQ``) stunnel listens on 127.0.0.1:PQ + SLOTS + i and
  carries what comes in over TLS to Q:PQ + i, checking that Q's certificate names Q.

A participant announces its locator 127.0.0.1:P + SLOTS + i; on every host that address leads
to it, locally or through the tunnel, so the port ranges of the hosts must not overlap. A
participant's initial peers are the slots of all hosts with a higher port: Fast DDS's TCP
transport connects from the lower listening port to the higher one, and two participants
that both connected to each other closed both connections (measured: no match at all). Both ends of every tunnel verify
the other's certificate against the stack's authority, TLS 1.3 only.
"""
from __future__ import annotations

import argparse
import ipaddress
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

#: Participants (processes) per host: ``run`` has 6 (its own monitor, the recorder and the four
#: nodes), ``fleet`` its watcher and its children.
SLOTS = 8
DEFAULT_PORT = 17400
LOOPBACK = "127.0.0.1"
#: Fast DDS's port mapping: the metatraffic unicast port of participant 0 of domain d.
PORT_BASE, DOMAIN_GAIN, METATRAFFIC_UNICAST_OFFSET = 7400, 250, 10
PARTICIPANT_ID = 0
FASTDDS_NS = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"
TRANSPORT_ID = "tank_tls_tcp"
#: SPDP announcements over TCP: every announcement goes to every slot of every host; a slot
#: that runs no process costs a tunnel connection that its host closes again.
LEASE_ANNOUNCEMENT_S = 1.0
#: Elements of the base profile's participant that the TLS profile replaces.
#: (A base profile that keeps the stack on one host, by its transports or by ignoring other
#: hosts' participants, must not keep the TLS mode's hosts apart.)
REPLACED_RTPS = ("userTransports", "useBuiltinTransports", "builtinTransports", "defaultUnicastLocatorList",
                 "defaultMulticastLocatorList", "participantID", "ignore_participant_flags")
REPLACED_BUILTIN = ("initialPeersList", "metatrafficUnicastLocatorList", "metatrafficMulticastLocatorList",
                    "ignore_participant_flags")


@dataclass(frozen=True)
class Host:
    """A host of the stack: its address (IP or DNS name) and its port (the first of its range)."""

    address: str
    port: int

    def tls_port(self, slot: int) -> int:
        return self.port + slot

    def participant_port(self, slot: int) -> int:
        return self.port + SLOTS + slot

    @property
    def ports(self) -> range:
        return range(self.port, self.port + 2 * SLOTS)

    def is_ip(self) -> bool:
        try:
            ipaddress.ip_address(self.address)
        except ValueError:
            return False
        return True


def check_port(port: int, what: str) -> int:
    if not 1024 <= port <= 65535 - 2 * SLOTS:
        raise ValueError(f"{what}: port {port} out of range 1024..{65535 - 2 * SLOTS}")
    return port


def parse_peer(text: str) -> Host:
    """``HOST[:PORT]`` -> Host (port DEFAULT_PORT if none); ValueError with the reason."""
    address, sep, port = text.rpartition(":")
    if not sep:
        address, port = text, str(DEFAULT_PORT)
    address = address.strip("[]")
    if not address or any(c.isspace() for c in address):
        raise ValueError(f"--peers {text!r}: expected HOST[:PORT]")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--peers {text!r}: port {port!r} is not a number") from None
    return Host(address, check_port(number, f"--peers {text}"))


@dataclass(frozen=True)
class Plan:
    """The hosts of a TLS run as this host sees them: itself (its port) and its peers."""

    port: int
    peers: tuple[Host, ...]

    def __post_init__(self) -> None:
        check_port(self.port, "--tls-port")
        if not self.peers:
            raise ValueError("--keys needs --peers: the other hosts of the stack")
        ranges = [("this host (--tls-port)", range(self.port, self.port + 2 * SLOTS))]
        ranges += [(f"peer {p.address}:{p.port}", p.ports) for p in self.peers]
        for i, (a, ra) in enumerate(ranges):
            for b, rb in ranges[i + 1:]:
                if ra.start < rb.stop and rb.start < ra.stop:
                    raise ValueError(f"the ports of {a} [{ra.start}, {ra.stop}) and {b} [{rb.start}, {rb.stop}) "
                                     f"overlap: give each host its own port, {2 * SLOTS} apart at least")

    @property
    def own(self) -> Host:
        return Host(LOOPBACK, self.port)

    def participant_ports(self) -> list[int]:
        """Every participant port of the stack (this host's and the peers')."""
        return [h.participant_port(s) for h in (self.own, *self.peers) for s in range(SLOTS)]


def metatraffic_port(domain_id: int) -> int:
    return PORT_BASE + DOMAIN_GAIN * domain_id + METATRAFFIC_UNICAST_OFFSET + 2 * PARTICIPANT_ID


def _q(tag: str) -> str:
    return f"{{{FASTDDS_NS}}}{tag}"


def _sub(parent: ET.Element, tag: str, text: str | None = None) -> ET.Element:
    element = ET.SubElement(parent, _q(tag))
    if text is not None:
        element.text = text
    return element


def _remove(parent: ET.Element, tags: tuple[str, ...]) -> None:
    for tag in tags:
        for element in parent.findall(_q(tag)):
            parent.remove(element)


def participant_profile(base: str, plan: Plan, slot: int, domain_id: int) -> str:
    """The Fast DDS profile of the process in ``slot``: the stack's base profile (XML text:
    its discovery timing and writer profiles) with the TCPv4 transport on 127.0.0.1 and the
    initial peers of the plan instead of its transports and peers."""
    if not 0 <= slot < SLOTS:
        raise ValueError(f"slot {slot} out of range 0..{SLOTS - 1}: at most {SLOTS} processes per host")
    ET.register_namespace("", FASTDDS_NS)
    root = ET.fromstring(base)
    _remove(root, ("transport_descriptors",))
    descriptors = ET.Element(_q("transport_descriptors"))
    root.insert(0, descriptors)
    descriptor = _sub(descriptors, "transport_descriptor")
    _sub(descriptor, "transport_id", TRANSPORT_ID)
    _sub(descriptor, "type", "TCPv4")
    _sub(_sub(descriptor, "interfaceWhiteList"), "address", LOOPBACK)
    _sub(_sub(descriptor, "listening_ports"), "port", str(plan.own.participant_port(slot)))
    _sub(descriptor, "enable_tcp_nodelay", "true")
    _sub(descriptor, "maxInitialPeersRange", "1")
    participants = [p for p in root.findall(_q("participant")) if p.get("is_default_profile") == "true"]
    if not participants:
        raise ValueError("the base Fast DDS profile has no default participant profile")
    rtps = participants[0].find(_q("rtps"))
    if rtps is None:
        rtps = _sub(participants[0], "rtps")
    _remove(rtps, REPLACED_RTPS)
    builtin = rtps.find(_q("builtin"))
    if builtin is None:
        builtin = _sub(rtps, "builtin")
    _remove(builtin, REPLACED_BUILTIN)
    peers = _sub(builtin, "initialPeersList")
    own_port = plan.own.participant_port(slot)
    for port in plan.participant_ports():
        if port <= own_port:  # Fast DDS's TCP rule: the lower listening port connects
            continue
        tcp = _sub(_sub(peers, "locator"), "tcpv4")
        _sub(tcp, "address", LOOPBACK)
        _sub(tcp, "physical_port", str(port))
        _sub(tcp, "port", str(metatraffic_port(domain_id)))
    discovery = builtin.find(_q("discovery_config"))
    if discovery is None:
        discovery = _sub(builtin, "discovery_config")
    _remove(discovery, ("leaseAnnouncement",))
    lease = _sub(discovery, "leaseAnnouncement")
    _sub(lease, "sec", str(int(LEASE_ANNOUNCEMENT_S)))
    _sub(lease, "nanosec", str(int(round((LEASE_ANNOUNCEMENT_S % 1) * 1e9))))
    # the schema wants userTransports and useBuiltinTransports before builtin
    index = list(rtps).index(builtin)
    rtps.insert(index, ET.Element(_q("useBuiltinTransports")))
    rtps[index].text = "false"
    transports = ET.Element(_q("userTransports"))
    _sub(transports, "transport_id", TRANSPORT_ID)
    rtps.insert(index, transports)
    participant_id = ET.Element(_q("participantID"))
    participant_id.text = str(PARTICIPANT_ID)
    rtps.insert(index, participant_id)
    return ET.tostring(root, encoding="unicode", xml_declaration=True)


@dataclass(frozen=True)
class TunnelFiles:
    """The files stunnel reads: the authority, this host's certificate, its key (decrypted)."""

    ca: Path
    certificate: Path
    key: Path
    log: Path


def tunnel_configuration(plan: Plan, files: TunnelFiles) -> str:
    """stunnel's configuration of this host: a TLS server per own slot, a TLS client per slot of
    each peer; both ends verify the peer's chain against the authority, TLS 1.3 only."""
    lines = [
        "; made by tank_bringup_scripts.secure_links for one run",
        "foreground = yes", "pid =", f"output = {files.log}", "debug = 5", "syslog = no",
        f"cert = {files.certificate}", f"key = {files.key}", f"CAfile = {files.ca}",
        "verifyChain = yes", "requireCert = yes", "sslVersionMin = TLSv1.3",
        "socket = l:TCP_NODELAY=1", "socket = r:TCP_NODELAY=1", "",
    ]
    for slot in range(SLOTS):
        lines += [f"[in{slot}]", f"accept = 0.0.0.0:{plan.own.tls_port(slot)}",
                  f"connect = {LOOPBACK}:{plan.own.participant_port(slot)}", ""]
    for peer in plan.peers:
        check = f"checkIP = {peer.address}" if peer.is_ip() else f"checkHost = {peer.address}"
        for slot in range(SLOTS):
            lines += [f"[out-{peer.address}-{slot}]", "client = yes",
                      f"accept = {LOOPBACK}:{peer.participant_port(slot)}",
                      f"connect = {peer.address}:{peer.tls_port(slot)}", check, ""]
    return "\n".join(lines)


def listening_ports(plan: Plan) -> set[tuple[str, int]]:
    """(address, port) of every socket stunnel listens on for ``plan``."""
    own = {("0.0.0.0", plan.own.tls_port(s)) for s in range(SLOTS)}
    return own | {(LOOPBACK, p.participant_port(s)) for p in plan.peers for s in range(SLOTS)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("TLS mode: authenticated, encrypted links between hosts (docs/security.md)")
    group.add_argument("--peers", nargs="+", default=[], metavar="HOST[:PORT]",
                       help=f"the other hosts of the stack and their --tls-port (default {DEFAULT_PORT}); with --keys")
    group.add_argument("--keys", type=Path, metavar="DIR",
                       help="this host's key directory (made by python -m tank_bringup_scripts.keys host)")
    group.add_argument("--tls-port", type=int, default=DEFAULT_PORT,
                       help=f"first of this host's {2 * SLOTS} ports (TLS on the first {SLOTS}; default {DEFAULT_PORT})")
    group.add_argument("--key-password-file", type=Path, help="the password of an encrypted host.key")


def plan_from_arguments(args: argparse.Namespace) -> Plan | None:
    """The plan of ``--peers``/``--keys`` (None without --keys); ValueError if inconsistent."""
    if args.keys is None:
        if args.peers:
            raise ValueError("--peers needs --keys: the links to peers are TLS links")
        return None
    if getattr(args, "network_discovery", False):
        raise ValueError("--keys and --network-discovery exclude each other: the TLS mode has no UDP discovery")
    return Plan(args.tls_port, tuple(parse_peer(p) for p in args.peers))
