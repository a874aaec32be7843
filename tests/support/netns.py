"""Simulated hosts for tests: network namespaces joined to this one by veth pairs (iproute2).

:class:`Hosts` is a context manager that removes, on leaving, every link and namespace
it made (links first: deleting this side's end of a veth pair deletes its peer too).
Each host is a namespace with loopback up and the far end ``<veth>b`` of a veth pair,
addressed ``address/24``; this side's end ``<veth>a`` either holds an address of its
own or is a port of a bridge (:meth:`Hosts.bridge`) that holds it. Commands run in a
host with :meth:`Hosts.exec_prefix`, with a /dev/shm of its own if asked.
"""
from __future__ import annotations

import os
import shutil
import subprocess

#: Longest one ``ip`` command may take [s].
IP_TIMEOUT = 10
#: Prefix length of every address [bits].
PREFIX = 24


def cannot_make_netns() -> str:
    """Why this process cannot make network namespaces, or "" if it can."""
    if os.geteuid() != 0:
        return "needs root"
    if shutil.which("ip") is None:
        return "needs iproute2 (ip)"
    return ""


def ip(*args: str) -> None:
    """``ip ARGS``; CalledProcessError if it fails."""
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=IP_TIMEOUT)


class Hosts:
    """Network namespaces and the links to them, removed on :meth:`close` (or leaving ``with``)."""

    def __init__(self) -> None:
        self.links: list[str] = []
        self.namespaces: list[str] = []

    def __enter__(self) -> Hosts:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def bridge(self, name: str, address: str) -> None:
        """A bridge ``name`` on this side, up, with ``address``."""
        ip("link", "add", name, "type", "bridge")
        self.links.append(name)
        ip("addr", "add", f"{address}/{PREFIX}", "dev", name)
        ip("link", "set", name, "up")

    def host(self, namespace: str, veth: str, address: str, here: str | None = None,
             bridge: str | None = None) -> None:
        """Namespace ``namespace`` with ``<veth>b`` at ``address``; this side's ``<veth>a``
        at ``here`` or a port of ``bridge``."""
        ip("netns", "add", namespace)
        self.namespaces.append(namespace)
        near, far = veth + "a", veth + "b"
        ip("link", "add", near, "type", "veth", "peer", "name", far)
        self.links.append(near)
        if bridge is not None:
            ip("link", "set", near, "master", bridge)
        if here is not None:
            ip("addr", "add", f"{here}/{PREFIX}", "dev", near)
        ip("link", "set", near, "up")
        ip("link", "set", far, "netns", namespace)
        ip("-n", namespace, "addr", "add", f"{address}/{PREFIX}", "dev", far)
        ip("-n", namespace, "link", "set", far, "up")
        ip("-n", namespace, "link", "set", "lo", "up")

    @staticmethod
    def exec_prefix(namespace: str, own_shm: bool = False) -> list[str]:
        """The command prefix that runs a command in ``namespace``; with ``own_shm`` also in a
        mount namespace of its own with an empty /dev/shm (a tmpfs), as on another machine:
        Fast DDS's shared memory then links it to nothing on this side."""
        prefix = ["ip", "netns", "exec", namespace]
        if own_shm:
            prefix += ["unshare", "--mount", "sh", "-c", 'mount -t tmpfs tmpfs /dev/shm && exec "$@"', "sh"]
        return prefix

    def close(self) -> None:
        """Delete the links, then the namespaces, made so far (failures ignored)."""
        for link in reversed(self.links):
            subprocess.run(["ip", "link", "del", link], capture_output=True, timeout=IP_TIMEOUT)
        for namespace in reversed(self.namespaces):
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True, timeout=IP_TIMEOUT)
        self.links.clear()
        self.namespaces.clear()
