"""The OPC UA rig of the bridge tests: certificates, the PLC stand-in and the bridge as real
processes, and an OPC UA client of the test's own (asyncua) to look at and fault the stand-in.

:class:`OpcUaRig` makes, in a test's directory, the stand-in's and the bridge's certificates,
an untrusted client's and an impostor server's, and a password file; it starts
``python -m tank_plant.opcua_server`` (waiting for its ``stand-in ready`` line) and
``python -m tank_plant.opcua_bridge`` with their parameters. :meth:`OpcUaRig.client` runs one
coroutine against the stand-in in a session of the trusted bridge certificate. The stand-in
may run on another host (``address`` and ``server_prefix``: a network namespace's address and
its command prefix), so that a test can cut the network between it and the bridge.
"""
from __future__ import annotations

import asyncio
import sys
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any

import yaml
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

from support.processes import NodeProcess, ros_value, wait_for
from tank_bringup_scripts.opcua_plant import free_port
from tank_plant.opcua_certs import BRIDGE_URI, STAND_IN_URI, make_certificate
from tank_plant.opcua_tags import NAMESPACE_URI, STAND_IN_TAGS

PASSWORD = "correct horse battery staple"
#: Wall seconds allowed for the stand-in to serve.
STAND_IN_START = 60.0


class OpcUaRig:
    def __init__(self, directory: Path, env: dict[str, str], address: str = "127.0.0.1",
                 server_prefix: Sequence[str] = ()) -> None:
        self.dir, self.env, self.server_prefix = Path(directory), env, list(server_prefix)
        keys = self.dir / "keys"
        self.server = make_certificate(keys, "stand_in", STAND_IN_URI, server=True,
                                       hostnames=("localhost", "127.0.0.1", address))
        self.bridge = make_certificate(keys, "bridge", BRIDGE_URI)
        self.stranger = make_certificate(keys, "stranger", BRIDGE_URI)  # a client the stand-in does not trust
        self.impostor = make_certificate(keys, "impostor", STAND_IN_URI, server=True)  # not the stand-in's
        self.password_file = keys / "password"
        self.password_file.write_text(PASSWORD + "\n")
        self.port = free_port()
        self.endpoint = f"opc.tcp://{address}:{self.port}/tank"

    def start_server(self, plant: dict[str, Any] | None = None, name: str = "stand_in") -> NodeProcess:
        """The stand-in with the plant parameters ``plant`` (e.g. command_timeout), once it serves."""
        argv = [*self.server_prefix, sys.executable, "-m", "tank_plant.opcua_server", "--endpoint", self.endpoint,
                "--certificate", str(self.server.certificate), "--private-key", str(self.server.private_key),
                "--trust", str(self.bridge.certificate), "--password-file", str(self.password_file)]
        if plant:
            path = self.dir / f"{name}_plant.yaml"
            path.write_text(yaml.safe_dump({"/**": {"ros__parameters": plant}}))
            argv += ["--params-file", str(path)]
        server = NodeProcess(argv, self.env, self.dir / f"{name}.log", capture=True)
        wait_for(lambda: any("stand-in ready" in line for line in server.lines) or not server.alive(),
                 STAND_IN_START, "the stand-in to serve")
        assert server.alive(), server.output()
        return server

    def bridge_parameters(self, **overrides: Any) -> dict[str, Any]:
        values = {"endpoint": self.endpoint, "security.certificate": str(self.bridge.certificate),
                  "security.private_key": str(self.bridge.private_key),
                  "security.server_certificate": str(self.server.certificate),
                  "security.password_file": str(self.password_file)}
        values.update(overrides)
        return values

    def start_bridge(self, name: str = "bridge", **overrides: Any) -> NodeProcess:
        args = ["-r", "__ns:=/tank"]
        for key, value in self.bridge_parameters(**overrides).items():
            args += ["-p", f"{key}:={ros_value(value)}"]
        return NodeProcess.module("tank_plant.opcua_bridge", args, self.env, self.dir / f"{name}.log")

    # -- the test's own client -------------------------------------------------------------
    def client(self, work: Callable[[Client, Callable[[str], ua.NodeId]], Awaitable[Any]],
               certificate=None, password: str = PASSWORD) -> Any:
        """``await work(client, node)`` in a session (``node(role)``: the stand-in's node id of a
        role of :data:`STAND_IN_TAGS`); raises what the connection raises."""
        pair = certificate or self.bridge

        async def run() -> Any:
            client = Client(self.endpoint, timeout=3.0)
            client.application_uri = BRIDGE_URI
            client.set_user("tank")
            client.set_password(password)
            await client.set_security(SecurityPolicyBasic256Sha256, str(pair.certificate), str(pair.private_key),
                                      server_certificate=str(self.server.certificate))
            await client.connect()
            try:
                idx = await client.get_namespace_index(NAMESPACE_URI)
                return await work(client, lambda role: ua.NodeId(STAND_IN_TAGS[role], idx))
            finally:
                await client.disconnect()

        return asyncio.run(run())

    def read(self, role: str) -> Any:
        async def work(client, node):
            return await client.get_node(node(role)).read_value()
        return self.client(work)

    def write(self, role: str, value: Any, kind: ua.VariantType) -> None:
        async def work(client, node):
            await client.get_node(node(role)).write_value(ua.DataValue(ua.Variant(value, kind)))
        self.client(work)
