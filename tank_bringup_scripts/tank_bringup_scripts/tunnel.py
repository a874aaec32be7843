"""The TLS mode at run time: check the key directory, start this host's stunnel for the run,
write each process's Fast DDS profile (see tank_bringup_scripts.secure_links for the design).

:func:`open_links` refuses to start, naming the file, on a missing or unreadable key file, a
wrong password, a certificate that does not match its key or is not the authority's; it
returns :class:`Links`, whose :meth:`Links.environment` is the environment of the process in a
slot, and whose :meth:`Links.close` stops stunnel. The decrypted key stunnel reads lives in the
run's own directory (0700), 0600, and is removed at close.
"""
from __future__ import annotations

import shutil
import signal
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from tank_bringup_scripts.discovery import NETWORK_RANGE, PROFILE_VARIABLE, RANGE_VARIABLE
from tank_bringup_scripts.keys import KeyFileError, _write_private, check_key_directory, key_bytes, read_password
from tank_bringup_scripts.secure_links import (
    SLOTS, Plan, TunnelFiles, listening_ports, participant_profile, plan_from_arguments, tunnel_configuration)

STUNNEL_NAMES = ("stunnel4", "stunnel")
#: Wall seconds stunnel may take to listen on every port, and to stop.
START_TIMEOUT, STOP_TIMEOUT = 10.0, 5.0
POLL = 0.02
LISTEN_STATE = "0A"  # TCP_LISTEN in /proc/net/tcp
#: Variables that would give the nodes other transports or peers than the profile's.
CLEARED_VARIABLES = ("FASTDDS_BUILTIN_TRANSPORTS", "ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY")


class TunnelError(RuntimeError):
    """stunnel is missing or did not start; the message says why."""


def stunnel_binary() -> str:
    for name in STUNNEL_NAMES:
        path = shutil.which(name)
        if path:
            return path
    raise TunnelError("the TLS mode needs stunnel (Debian/Ubuntu: apt-get install stunnel4)")


def _listening(pid: int) -> set[tuple[str, int]]:
    """(address, port) of the TCP sockets listening in the network namespace of process
    ``pid`` (its /proc/PID/net/tcp: psutil sees this process's namespace only)."""
    import socket
    import struct

    try:
        rows = Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]
    except OSError:
        return set()
    out = set()
    for row in rows:
        fields = row.split()
        if fields[3] != LISTEN_STATE:
            continue
        address, port = fields[1].split(":")
        out.add((socket.inet_ntoa(struct.pack("<I", int(address, 16))), int(port, 16)))
    return out


class Links:
    """This host's stunnel and the profiles of its slots for one run."""

    def __init__(self, plan: Plan, env: dict[str, str], directory: Path, process: subprocess.Popen,
                 files: TunnelFiles) -> None:
        self.plan, self.env, self.directory, self.process, self.files = plan, env, directory, process, files
        self.base = Path(env[PROFILE_VARIABLE]).read_text()
        self.domain_id = int(env["ROS_DOMAIN_ID"])

    def environment(self, slot: int) -> dict[str, str]:
        """The environment of the process in ``slot`` (0: the run script's own node)."""
        if slot >= SLOTS:
            raise TunnelError(f"the TLS mode has {SLOTS} processes per host; this run needs more")
        profile = self.directory / f"fastdds_slot{slot}.xml"
        if not profile.exists():
            profile.write_text(participant_profile(self.base, self.plan, slot, self.domain_id))
        env = {k: v for k, v in self.env.items() if k not in CLEARED_VARIABLES}
        # SUBNET: rmw_fastrtps leaves the profile's transports and peers alone
        env.update({PROFILE_VARIABLE: str(profile), RANGE_VARIABLE: NETWORK_RANGE})
        return env

    def enter(self, env: dict[str, str]) -> dict[str, str]:
        """Slot 0's environment, for this process's own node: also removes from os.environ
        what that environment leaves out (os.environ.update cannot)."""
        import os

        for name in CLEARED_VARIABLES:
            os.environ.pop(name, None)
        return self.environment(0)

    def alive(self) -> bool:
        return self.process.poll() is None

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.files.key.unlink(missing_ok=True)


def open_links(plan: Plan, keys: Path, password_file: Path | None, env: dict[str, str], workdir: Path,
               prefix: Sequence[str] = ()) -> Links:
    """Check the keys, start stunnel (after the command ``prefix``, e.g. ``ip netns exec NS``,
    which must exec it), wait until it listens on every port of ``plan``.
    KeyFileError (names the file) or TunnelError (why stunnel did not start)."""
    password = read_password(password_file)
    checked, key = check_key_directory(keys, password)
    binary = stunnel_binary()
    directory = workdir / "tls"
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    files = TunnelFiles(checked.ca.resolve(), checked.certificate.resolve(), directory / "host.key",
                        directory / "stunnel.log")
    _write_private(files.key, key_bytes(key))
    config = directory / "stunnel.conf"
    config.write_text(tunnel_configuration(plan, files))
    from tank_bringup_scripts.run import _die_with_parent  # here: run imports this module

    process = subprocess.Popen([*prefix, binary, str(config)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
    links = Links(plan, env, directory, process, files)
    wanted, deadline = listening_ports(plan), time.monotonic() + START_TIMEOUT
    while not wanted <= _listening(process.pid):
        if process.poll() is not None or time.monotonic() > deadline:
            links.close()
            log = files.log.read_text(errors="replace")[-2000:] if files.log.exists() else ""
            raise TunnelError(f"stunnel did not listen on the TLS mode's ports ({config}):\n{log}")
        time.sleep(POLL)
    return links


def start_from_arguments(parser, args, env: dict[str, str], workdir: Path) -> Links | None:
    """The TLS links of ``--peers``/``--keys`` (None without --keys). A bad option exits
    through ``parser.error``; a bad key file or a failed stunnel exits with status 2 and the
    reason, before any node starts."""
    import sys

    try:
        plan = plan_from_arguments(args)
    except ValueError as exc:
        parser.error(str(exc))
    if plan is None:
        return None
    try:
        return open_links(plan, args.keys, args.key_password_file, env, workdir)
    except (KeyFileError, TunnelError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
