"""The bridge's OPC UA side (asyncua, no rclpy): the secured session to the PLC, in its own thread.

:class:`PlcLink` runs an asyncio event loop in a thread beside the rclpy executor. It keeps one
session to the PLC: it connects (Basic256Sha256, the client's certificate, user name and
password), and on a failure (server down, a request without an answer within ``timeout``)
drops the session and connects again after the :class:`~tank_plant.opcua_tags.Backoff`'s
delay. Before it sends anything encrypted it fetches the server's endpoints and refuses a
server whose certificate is not the trusted one. While sampling, at each sample instant
t_k = t_0 + k*T_s of the wall clock it reads the tags in one request and hands the readings
(or why there are none) to ``on_sample``; :meth:`PlcLink.write` writes the setpoint and the
heartbeat in one request. ``on_sample`` and ``on_state`` run in the link's thread.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import datetime
import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from asyncua import Client, ua
from asyncua.crypto import security_policies
from cryptography import x509
from cryptography.hazmat.primitives import hashes

from tank_plant.opcua_tags import Backoff, Reading

POLICIES = {"Basic256Sha256": security_policies.SecurityPolicyBasic256Sha256}
MODES = {"SignAndEncrypt": ua.MessageSecurityMode.SignAndEncrypt, "Sign": ua.MessageSecurityMode.Sign}
#: The link's state after :meth:`PlcLink.stop`.
STOPPED = "stopped"
#: Wall seconds the link waits for its thread's loop to stop.
STOP_WAIT = 3.0


class UntrustedServer(Exception):
    """The server presented a certificate other than the one the bridge trusts."""


@dataclass(frozen=True)
class SecuritySettings:
    policy: str
    mode: str
    certificate: str
    private_key: str
    server_certificate: str
    user: str
    password: str = field(repr=False)
    application_uri: str

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"security.policy must be one of {list(POLICIES)}, got {self.policy!r}")
        if self.mode not in MODES:
            raise ValueError(f"security.mode must be one of {list(MODES)}, got {self.mode!r}")
        for name in ("certificate", "private_key", "server_certificate", "user", "password"):
            if not getattr(self, name):
                raise ValueError(f"security.{name} must be given")


@dataclass(frozen=True)
class LinkSettings:
    """``tags``: role -> node id (``ns=I;s=...`` or ``nsu=URI;s=...``); ``timeout`` [s] per request."""

    endpoint: str
    tags: Mapping[str, str]
    security: SecuritySettings
    timeout: float = 1.0
    backoff: Backoff = field(default_factory=Backoff)


def _trusted_fingerprint(path: str) -> bytes:
    data = open(path, "rb").read()
    cert = x509.load_pem_x509_certificate(data) if data.startswith(b"-----") else x509.load_der_x509_certificate(data)
    return cert.fingerprint(hashes.SHA256())


class PlcLink:
    """One PLC session, kept up from its own thread (see the module docstring)."""

    def __init__(self, settings: LinkSettings, on_state: Callable[[bool, str], None]) -> None:
        self.settings, self._on_state = settings, on_state
        self._trusted = _trusted_fingerprint(settings.security.server_certificate)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="opcua", daemon=True)
        self._client: Client | None = None
        self._nodes: dict[str, ua.NodeId] = {}
        self._lost = asyncio.Event()
        self._stopping = False
        self._tasks: list[asyncio.Task] = []
        self.connected = False
        self.reason = "not connected yet"
        self.attempts = 0
        self.connections = 0
        self.log = logging.getLogger("opcua_link")

    # -- thread ------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        self.submit(self._start_connection_task()).result()

    def submit(self, coroutine) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop)

    async def _start_connection_task(self) -> None:
        self._tasks.append(asyncio.create_task(self._keep_connected()))

    def stop(self) -> None:
        """Stop sampling, close the session, end the thread."""
        if not self._thread.is_alive():
            return
        try:
            self.submit(self._shutdown()).result(STOP_WAIT)
        except (concurrent.futures.TimeoutError, RuntimeError):
            pass
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(STOP_WAIT)

    async def _shutdown(self) -> None:
        self._stopping = True
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self._disconnect(STOPPED)

    # -- connection --------------------------------------------------------------------
    def _set_state(self, connected: bool, reason: str) -> None:
        changed = connected != self.connected or reason != self.reason
        self.connected, self.reason = connected, reason
        if changed:
            self._on_state(connected, reason)

    async def _keep_connected(self) -> None:
        backoff = self.settings.backoff
        while not self._stopping:
            self.attempts += 1
            try:
                await self._connect()
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - every failure to connect is retried
                await self._disconnect(f"cannot connect to {self.settings.endpoint}: {_describe(exc)}")
                await asyncio.sleep(backoff.next_delay())
                continue
            backoff.reset()
            self.connections += 1
            self._lost.clear()
            self._set_state(True, "connected")
            await self._lost.wait()

    async def _connect(self) -> None:
        s, sec = self.settings, self.settings.security
        probe = Client(s.endpoint, timeout=s.timeout)
        endpoints = await asyncio.wait_for(probe.connect_and_get_server_endpoints(), s.timeout * 2)
        endpoint = Client.find_endpoint(endpoints, MODES[sec.mode], POLICIES[sec.policy].URI)
        presented = x509.load_der_x509_certificate(_first_certificate(endpoint.ServerCertificate))
        if presented.fingerprint(hashes.SHA256()) != self._trusted:
            raise UntrustedServer(f"the server's certificate (SHA-256 {presented.fingerprint(hashes.SHA256()).hex()[:16]}"
                                  f"..., {presented.subject.rfc4514_string()}) is not the trusted "
                                  f"{sec.server_certificate}")
        client = Client(s.endpoint, timeout=s.timeout)
        client.application_uri = sec.application_uri
        client.set_user(sec.user)
        client.set_password(sec.password)
        await client.set_security(POLICIES[sec.policy], sec.certificate, sec.private_key,
                                  server_certificate=sec.server_certificate, mode=MODES[sec.mode])
        self._client = client
        await asyncio.wait_for(client.connect(), s.timeout * 4)
        self._nodes = {role: await self._resolve(client, node_id) for role, node_id in s.tags.items() if node_id}

    @staticmethod
    async def _resolve(client: Client, node_id: str) -> ua.NodeId:
        if node_id.startswith("nsu="):
            uri, _, rest = node_id[4:].partition(";")
            node_id = f"ns={await client.get_namespace_index(uri)};{rest}"
        return ua.NodeId.from_string(node_id)

    async def _disconnect(self, reason: str) -> None:
        client, self._client = self._client, None
        self._set_state(False, reason)
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), self.settings.timeout)
            except Exception:  # noqa: BLE001 - the session is given up anyway
                client.disconnect_socket()

    async def _lose(self, exc: BaseException) -> None:
        await self._disconnect(f"connection lost: {_describe(exc)}")
        self._lost.set()

    # -- reading and writing -------------------------------------------------------------
    async def read(self, roles: list[str]) -> dict[str, Reading] | None:
        """The readings of ``roles`` in one request, None if not connected (or lost now)."""
        client = self._client
        if client is None or not self.connected:
            return None
        try:
            values = await client.uaclient.read_attributes([self._nodes[r] for r in roles], ua.AttributeIds.Value)
        except Exception as exc:  # noqa: BLE001 - a lost or failing session
            await self._lose(exc)
            return None
        now = datetime.datetime.now(datetime.timezone.utc)
        out = {}
        for role, dv in zip(roles, values):
            status = dv.StatusCode if dv.StatusCode is not None else ua.StatusCode()
            stamp = dv.SourceTimestamp
            age = None if stamp is None else (now - stamp.replace(tzinfo=stamp.tzinfo or datetime.timezone.utc)).total_seconds()
            out[role] = Reading(raw=None if dv.Value is None else dv.Value.Value, good=status.is_good(),
                                status=status.name, age=age)
        return out

    async def _write(self, values: Mapping[str, tuple[object, ua.VariantType]]) -> dict[str, str] | None:
        client = self._client
        if client is None or not self.connected:
            return None
        roles = [r for r in values if r in self._nodes]
        try:
            statuses = await client.uaclient.write_attributes(
                [self._nodes[r] for r in roles], [ua.DataValue(ua.Variant(*values[r])) for r in roles])
        except Exception as exc:  # noqa: BLE001
            await self._lose(exc)
            return None
        return {r: s.name for r, s in zip(roles, statuses)}

    def write(self, values: Mapping[str, tuple[object, ua.VariantType]]) -> concurrent.futures.Future:
        """Write ``values`` (role -> (value, variant type)) in one request; the future's result:
        role -> status name (``Good`` or why the PLC refused it), None if not connected."""
        return self.submit(self._write(values))

    # -- sampling ------------------------------------------------------------------------
    def start_sampling(self, period: float, roles: list[str],
                       on_sample: Callable[[int, dict[str, Reading] | None], None]) -> None:
        """From now on, at every t_k = t_0 + k*``period`` (t_0 now), read ``roles`` and call
        ``on_sample(k, readings or None)``; a late instant delays its sample only."""
        self.submit(self._start_sampler(period, roles, on_sample)).result()

    async def _start_sampler(self, period, roles, on_sample) -> None:
        self._tasks.append(asyncio.create_task(self._sampler(period, roles, on_sample), name="sampler"))

    def stop_sampling(self) -> None:
        self.submit(self._stop_sampler()).result(STOP_WAIT)

    async def _stop_sampler(self) -> None:
        for task in [t for t in self._tasks if t.get_name() == "sampler"]:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            self._tasks.remove(task)

    async def _sampler(self, period, roles, on_sample) -> None:
        start = time.monotonic()
        k = 0
        while True:
            readings = await self.read(roles)
            on_sample(k, readings)
            now = time.monotonic()
            k = max(k + 1, int((now - start) / period) + 1)
            await asyncio.sleep(start + k * period - time.monotonic())


def _first_certificate(chain: bytes) -> bytes:
    """The first DER certificate of a (possibly chained) ServerCertificate."""
    length = int.from_bytes(chain[2:4], "big") + 4 if chain[1] == 0x82 else len(chain)
    return chain[:length]


def _describe(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if text != type(exc).__name__ else text
