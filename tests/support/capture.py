"""A packet capture on one network interface for the security tests: a raw AF_PACKET socket
(needs root) read in a thread, every frame's bytes searched for marker strings (topic
names in clear text). With ``sources``, only IPv4 frames sent from those addresses count
(on a bridge, other hosts' multicast reaches every link); with ``tcp_only``, only TCP (a
host's ICMP "port unreachable" quotes the UDP packet it answers). :class:`Capture` is a context
manager; ``found`` holds the markers seen, ``frames`` and ``bytes`` what was counted.
"""
from __future__ import annotations

import select
import socket
import threading
from collections.abc import Iterable

ETH_P_ALL = 0x0003
ETHERTYPE = slice(12, 14)
IPV4 = b"\x08\x00"
IPV4_SOURCE = slice(26, 30)  # in the frame: 14 bytes of Ethernet header, then byte 12 of the IP header
IPV4_PROTOCOL = 23  # byte 9 of the IP header
TCP = 6
POLL = 0.1  # s
SNAPLEN = 65535


class Capture:
    def __init__(self, interface: str, markers: tuple[bytes, ...], sources: Iterable[str] | None = None,
                 tcp_only: bool = False) -> None:
        self.interface, self.markers, self.tcp_only = interface, markers, tcp_only
        self.sources = None if sources is None else {socket.inet_aton(a) for a in sources}
        self.found: set[bytes] = set()
        self.frames = self.bytes = 0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        self._sock.bind((interface, 0))
        self._thread = threading.Thread(target=self._read, daemon=True)

    def __enter__(self) -> Capture:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read(self) -> None:
        tail = b""  # the end of the previous frame: a marker is never split across frames, but cheap to allow
        while not self._stop.is_set():
            ready, _, _ = select.select([self._sock], [], [], POLL)
            if not ready:
                continue
            frame = self._sock.recv(SNAPLEN)
            if self.sources is not None and (frame[ETHERTYPE] != IPV4 or frame[IPV4_SOURCE] not in self.sources):
                continue
            if self.tcp_only and (len(frame) <= IPV4_PROTOCOL or frame[IPV4_PROTOCOL] != TCP):
                continue
            self.frames += 1
            self.bytes += len(frame)
            data = tail + frame
            for marker in self.markers:
                if marker in data:
                    self.found.add(marker)
            tail = frame[-64:]

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self._sock.close()
