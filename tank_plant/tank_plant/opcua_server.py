"""PLC stand-in: an OPC UA server (asyncua) with the tags of a tank whose physics is the simulator.

``python -m tank_plant.opcua_server --endpoint opc.tcp://127.0.0.1:4840/tank --certificate C
--private-key K --trust BRIDGE_CERT --user tank [--params-file F ...]``, the password from
``--password-file`` or the environment variable TANK_OPCUA_PASSWORD.

The tank is :class:`tank_plant.process.PlantProcess` (tank, valve, watchdog) on the wall clock:
every ``--scan-period`` seconds it is advanced to now and the level tag gets the measured level
(the plant's parameters: tank.yaml, plant.yaml, then the ``--params-file`` files, e.g. the
mismatch plant). A write of the setpoint tag is a command of the valve at that instant; with
none for ``command_timeout`` the PLC's watchdog sets the valve to ``failsafe_flow``
(Tank.FailsafeActive true) until the next write. Security is enforced: the only endpoint is
Basic256Sha256 SignAndEncrypt, a client certificate must be one of the ``--trust`` files, and
the only identity accepted is the user name with its password (no anonymous session).

For the fault tests the stand-in has two tags of its own: Simulation.LocalMode (true: the
setpoint is not writable, as a PLC switched to local operation refuses remote writes) and
Simulation.LevelFault (BadSensorFailure, nan, out_of_range: the level tag shows that fault;
frozen: the level tag is no longer updated).
It prints ``stand-in ready: ENDPOINT`` once it serves.
"""
from __future__ import annotations

import argparse
import asyncio
import datetime
import logging
import math
import signal
import sys
import time
from pathlib import Path

from asyncua import Server, ua
from asyncua.crypto.permission_rules import User, UserRole

from tank_plant.model import TankParameters
from tank_plant.opcua_certs import PASSWORD_VARIABLE, STAND_IN_URI, PinnedCertificates, load_certificates, read_password
from tank_plant.opcua_tags import LEVEL_FAULTS, NAMESPACE_URI, STAND_IN_TAGS
from tank_plant.params import package_config, read_parameter_files, require
from tank_plant.process import PlantProcess, ValveSettings
from tank_plant.simulator import DisturbanceProfile

DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840/tank"
#: Wall seconds between two updates of the level tag (a PLC's scan cycle).
SCAN_PERIOD = 0.05
#: The level reported by the out_of_range fault [m] (below any tank's range).
OUT_OF_RANGE_LEVEL = -1.0
READ_WRITE = ua.AccessLevel.CurrentRead.mask | ua.AccessLevel.CurrentWrite.mask
READ_ONLY = ua.AccessLevel.CurrentRead.mask


class PasswordUserManager:
    """One user, one password, on an encrypted channel only: everything else (anonymous, another
    name, a wrong password, a session on a channel without the client's certificate, where
    asyncua would take a user name and password in clear text) is refused."""

    def __init__(self, user: str, password: str) -> None:
        self._user, self._password = user, password
        self.refused = 0

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if certificate and username == self._user and password is not None and password == self._password:
            return User(role=UserRole.User)
        self.refused += 1
        logging.getLogger("stand-in").warning("refused the identity %r", username)
        return None


def plant_from_files(files: list[str]) -> tuple[PlantProcess, dict]:
    """The simulated tank of the plant's parameter files (tank.yaml, plant.yaml, then ``files``):
    as the plant node's, its clock starting at the stand-in's start."""
    paths = [str(package_config("tank_plant", "tank.yaml")), str(package_config("tank_plant", "plant.yaml")), *files]
    values = read_parameter_files(paths)
    source = ", ".join(paths)
    params = TankParameters.from_mapping(values, source=source)
    valve = ValveSettings.from_mapping(values, source=source)
    h0 = require(values, "initial_level", float, source)
    disturbance = DisturbanceProfile.from_lists(values["disturbance_profile.times"],
                                                values["disturbance_profile.values"]).plus_step(
        require(values, "disturbance", float, source), require(values, "disturbance_start", float, source))
    process = PlantProcess(params, h0, valve, disturbance=disturbance,
                           noise_std=require(values, "noise_std", float, source),
                           seed=require(values, "seed", int, source))
    return process, values


class StandIn:
    """The tags and the scan loop around one :class:`PlantProcess`."""

    def __init__(self, server: Server, process: PlantProcess, scan_period: float = SCAN_PERIOD,
                 write_log=None) -> None:
        self.server, self.process, self.scan_period = server, process, scan_period
        self.write_log = write_log  # a text file: "wall time [s] value" per setpoint write
        self._start = time.monotonic()
        self.nodes: dict = {}
        self.writes = 0
        self._local_mode = False

    def now(self) -> float:
        return time.monotonic() - self._start

    async def build(self) -> None:
        idx = await self.server.register_namespace(NAMESPACE_URI)
        objects = self.server.nodes.objects
        tank = await objects.add_object(ua.NodeId("Tank", idx), ua.QualifiedName("Tank", idx))
        simulation = await objects.add_object(ua.NodeId("Simulation", idx), ua.QualifiedName("Simulation", idx))
        p = self.process
        initial = {"level": (p.tank.measure(), ua.VariantType.Double), "flow_setpoint": (p.flow, ua.VariantType.Double),
                   "applied_flow": (p.flow, ua.VariantType.Double), "heartbeat": (0, ua.VariantType.UInt32),
                   "failsafe": (False, ua.VariantType.Boolean), "local_mode": (False, ua.VariantType.Boolean),
                   "level_fault": ("", ua.VariantType.String)}
        for role, node_id in STAND_IN_TAGS.items():
            parent = simulation if node_id.startswith("Simulation.") else tank
            value, kind = initial[role]
            node = await parent.add_variable(ua.NodeId(node_id, idx), ua.QualifiedName(node_id.split(".")[-1], idx),
                                             ua.Variant(value, kind))
            self.nodes[role] = node
        for role in ("flow_setpoint", "heartbeat", "local_mode", "level_fault"):
            await self.nodes[role].set_writable()
        self.server.set_attribute_value_setter(self.nodes["flow_setpoint"].nodeid, self._on_setpoint)

    def _on_setpoint(self, node_data, attr, datavalue: ua.DataValue) -> None:
        """A write of the setpoint: the valve's command from now on (clipped into its bounds)."""
        node_data.attributes[attr].value = datavalue
        value = datavalue.Value.Value if datavalue.Value is not None else None
        self.writes += 1
        if self.write_log is not None:
            self.write_log.write(f"{time.time():.6f} {value!r}\n")
            self.write_log.flush()
        reason = self.process.command(value if isinstance(value, float) else math.nan, self.now())
        if reason:
            logging.getLogger("stand-in").warning(reason)

    async def _set(self, role: str, value, kind: ua.VariantType, status: int = ua.StatusCodes.Good) -> None:
        await self.server.write_attribute_value(
            self.nodes[role].nodeid, ua.DataValue(ua.Variant(value, kind), StatusCode=ua.StatusCode(status),
                                                  SourceTimestamp=datetime.datetime.now(datetime.timezone.utc)))

    async def scan(self) -> None:
        """Advance the tank to now and refresh the read-only tags."""
        p = self.process
        was_failsafe = p.failsafe_active
        p.advance_to(self.now())
        if p.failsafe_active and not was_failsafe:
            logging.getLogger("stand-in").warning("watchdog: no setpoint write for %s s, valve to the fail-safe "
                                                  "flow %s m^3/s", p.valve.command_timeout, p.valve.failsafe_flow)
        fault = (await self.nodes["level_fault"].read_value()) or ""
        if fault not in LEVEL_FAULTS:
            logging.getLogger("stand-in").warning("unknown level fault %r (one of %s): none", fault, LEVEL_FAULTS)
            fault = ""
        level = p.tank.measure()
        if fault == "BadSensorFailure":
            await self._set("level", None, ua.VariantType.Null, ua.StatusCodes.BadSensorFailure)
        elif fault != "frozen":
            await self._set("level", math.nan if fault == "nan" else OUT_OF_RANGE_LEVEL if fault == "out_of_range"
                            else level, ua.VariantType.Double)
        await self._set("applied_flow", p.flow, ua.VariantType.Double)
        await self._set("failsafe", p.failsafe_active, ua.VariantType.Boolean)
        local = bool(await self.nodes["local_mode"].read_value())
        if local != self._local_mode:
            self._local_mode = local
            for attribute in (ua.AttributeIds.AccessLevel, ua.AttributeIds.UserAccessLevel):
                await self.server.write_attribute_value(
                    self.nodes["flow_setpoint"].nodeid,
                    ua.DataValue(ua.Variant(READ_ONLY if local else READ_WRITE, ua.VariantType.Byte)), attribute)
            logging.getLogger("stand-in").warning("local mode %s: the setpoint is %s", "on" if local else "off",
                                                  "read-only" if local else "writable")

    async def run(self, stop: asyncio.Event) -> None:
        next_scan = time.monotonic()
        while not stop.is_set():
            await self.scan()
            next_scan += self.scan_period
            try:
                await asyncio.wait_for(stop.wait(), max(next_scan - time.monotonic(), 0.0))
            except asyncio.TimeoutError:
                pass


async def serve(args: argparse.Namespace, password: str) -> int:
    process, _ = plant_from_files(args.params_file)
    server = Server(user_manager=PasswordUserManager(args.user, password))
    await server.init()
    server.set_endpoint(args.endpoint)
    server.set_server_name("tank PLC stand-in")
    await server.set_application_uri(STAND_IN_URI)
    server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
    server.set_identity_tokens([ua.UserNameIdentityToken])
    await server.load_certificate(str(args.certificate))
    await server.load_private_key(str(args.private_key))
    server.set_certificate_validator(PinnedCertificates(load_certificates(args.trust)))
    write_log = open(args.write_log, "w") if args.write_log else None
    stand_in = StandIn(server, process, args.scan_period, write_log)
    await stand_in.build()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for s in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(s, stop.set)
    async with server:
        print(f"stand-in ready: {args.endpoint}", flush=True)
        await stand_in.run(stop)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m tank_plant.opcua_server", description=__doc__.splitlines()[0])
    parser.add_argument("--endpoint", default=DEFAULT_ENDPOINT)
    parser.add_argument("--certificate", type=Path, required=True, help="the server's certificate (DER or PEM)")
    parser.add_argument("--private-key", type=Path, required=True, help="its private key (PEM)")
    parser.add_argument("--trust", action="append", default=[], required=True, metavar="CERT_OR_DIR",
                        help="a client certificate (or a directory of them) that may connect; may be repeated")
    parser.add_argument("--user", default="tank", help="the one user name accepted")
    parser.add_argument("--password-file", type=Path, help=f"the password (first line); default: ${PASSWORD_VARIABLE}")
    parser.add_argument("--params-file", action="append", default=[], help="plant parameter file (tank.*, "
                        "initial_level, noise_std, command_timeout, failsafe_flow ...); may be repeated")
    parser.add_argument("--write-log", type=Path, help="append 'wall time value' of each setpoint write (benchmark)")
    parser.add_argument("--scan-period", type=float, default=SCAN_PERIOD, help="wall seconds between level updates")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not 0.0 < args.scan_period <= 1.0:
        parser.error(f"--scan-period must lie in (0, 1] s, got {args.scan_period}")
    try:
        password = read_password(args.password_file)
        for path in (args.certificate, args.private_key, *args.trust):
            if not Path(path).exists():
                raise ValueError(f"{path} does not exist")
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    logging.basicConfig(level=logging.WARNING, format="[%(levelname)s] [%(name)s] %(message)s")
    try:
        return asyncio.run(serve(args, password))
    except (OSError, ValueError) as exc:
        print(f"[FATAL] stand-in cannot start: {exc}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
