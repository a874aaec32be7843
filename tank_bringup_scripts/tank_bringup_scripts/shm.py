"""The Fast DDS shared-memory files of a ROS domain that no live process holds, and their removal.

Fast DDS gives each shared-memory port of a domain three files in /dev/shm: ``fastrtps_portP``,
its lock ``fastrtps_portP_el`` and ``sem.fastrtps_portP_mutex``, with P a port of the domain's
range (RTPS port mapping: PORT_BASE + DOMAIN_GAIN * domain + [0, DOMAIN_GAIN)). A participant
killed with SIGKILL leaves them behind, the port's interprocess mutex sometimes locked; a later
participant of the same domain that got the same port then hung pushing to it (seen: the reference
publisher in ``destroy_node``, 4.5 s after SIGINT, SIGKILLed by the run script). run and fleet
remove, at their start, those of their domain that no live process maps or holds open (the
tests do it for each test's domain); Fast DDS makes them again for the next participant.
"""
from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

#: Fast DDS's port mapping (RTPS): the ports of domain d are PORT_BASE + DOMAIN_GAIN * d + [0, DOMAIN_GAIN).
PORT_BASE, DOMAIN_GAIN = 7400, 250
SHM = Path("/dev/shm")
PROC = Path("/proc")


def domain_port_files(domain: int) -> list[str]:
    """The names of every shared-memory file a port of ``domain`` may have."""
    ports = range(PORT_BASE + DOMAIN_GAIN * domain, PORT_BASE + DOMAIN_GAIN * (domain + 1))
    return [name for port in ports
            for name in (f"fastrtps_port{port}", f"fastrtps_port{port}_el", f"sem.fastrtps_port{port}_mutex")]


def stale_files(domain: int, present: Iterable[str], in_use: Iterable[str]) -> list[str]:
    """Of the files ``present`` in /dev/shm, the port files of ``domain`` not ``in_use``, sorted."""
    candidates = set(domain_port_files(domain))
    used = set(in_use)
    return sorted(name for name in present if name in candidates and name not in used)


def shm_in_use(proc: Path = PROC, shm: Path = SHM) -> set[str]:
    """The names of the files in ``shm`` that a live process (of ``proc``) maps or holds open."""
    prefix = f"{shm}/"
    used = set()
    for process in proc.iterdir():
        if not process.name.isdigit():
            continue
        try:
            used.update(line.rsplit("/", 1)[-1].strip() for line in (process / "maps").read_text().splitlines()
                        if f" {prefix}" in line)
            for fd in (process / "fd").iterdir():
                target = os.readlink(fd)
                if target.startswith(prefix):
                    used.add(target[len(prefix):])
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return used


def clear_stale_shared_memory(domain: int, shm: Path = SHM, proc: Path = PROC) -> list[str]:
    """Remove the port files of ``domain`` in ``shm`` that no live process uses; returns their names."""
    candidates = set(domain_port_files(domain))
    present = [p.name for p in shm.iterdir() if p.name in candidates] if shm.is_dir() else []
    if not present:
        return []
    removed = stale_files(domain, present, shm_in_use(proc, shm))
    for name in removed:
        (shm / name).unlink(missing_ok=True)
    return removed
