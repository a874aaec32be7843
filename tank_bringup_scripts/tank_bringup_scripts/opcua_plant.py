"""``run --plant opcua``: the OPC UA bridge in place of the simulated plant, and the PLC stand-in
when the bridge's configuration names no endpoint.

``--opcua-config FILE`` is the bridge's ROS parameter file (``endpoint``, ``tags.*``,
``security.*``: tank_plant/config/opcua_bridge.yaml). Without it, or without an ``endpoint``
in it, the run makes the certificates and a password in its working directory, starts
``python -m tank_plant.opcua_server`` on a free local port with the run's plant (the scenario's
initial level, noise, disturbance; ``--plant-params-file``) and points the bridge at it.
"""
from __future__ import annotations

import argparse
import os
import secrets
import socket
import sys
from pathlib import Path

import yaml

from tank_plant.opcua_certs import BRIDGE_URI, STAND_IN_URI, make_certificate
from tank_plant.params import read_parameter_files

PLANTS = ("sim", "opcua")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--plant", choices=PLANTS, default="sim",
                        help="sim: the simulated plant node; opcua: the OPC UA bridge to a PLC (--clock realtime)")
    parser.add_argument("--opcua-config", type=Path, metavar="YAML",
                        help="--plant opcua: the bridge's parameter file; without an endpoint in it, the PLC "
                             "stand-in is started")


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.plant == "sim":
        if args.opcua_config is not None:
            parser.error("--opcua-config needs --plant opcua")
        return
    if args.clock != "realtime":
        parser.error("--plant opcua runs on the wall clock: give --clock realtime")
    if args.opcua_config is not None and not args.opcua_config.is_file():
        parser.error(f"--opcua-config {args.opcua_config} is not a file")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_secret(path: Path, text: str) -> Path:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as handle:
        handle.write(text + "\n")
    return path


def stand_in(workdir: Path, plant_values: dict, plant_files: list[str]) -> tuple[list[str], dict]:
    """The stand-in's command line and the bridge's parameters for it (certificates and password
    made in ``workdir``; ``plant_values``: the run's plant parameters, e.g. initial_level)."""
    keys = workdir / "opcua"
    server = make_certificate(keys, "stand_in", STAND_IN_URI, server=True)
    bridge = make_certificate(keys, "bridge", BRIDGE_URI)
    password = _write_secret(keys / "password", secrets.token_urlsafe(18))
    plant_file = workdir / "stand_in_plant.yaml"
    plant_file.write_text(yaml.safe_dump({"/**": {"ros__parameters": plant_values}}))
    endpoint = f"opc.tcp://127.0.0.1:{free_port()}/tank"
    argv = [sys.executable, "-m", "tank_plant.opcua_server", "--endpoint", endpoint,
            "--certificate", str(server.certificate), "--private-key", str(server.private_key),
            "--trust", str(bridge.certificate), "--password-file", str(password),
            *[a for f in [*plant_files, str(plant_file)] for a in ("--params-file", f)]]
    bridge_parameters = {"endpoint": endpoint, "security": {
        "certificate": str(bridge.certificate), "private_key": str(bridge.private_key),
        "server_certificate": str(server.certificate), "password_file": str(password)}}
    return argv, bridge_parameters


def needs_stand_in(config_file: Path | None) -> bool:
    return config_file is None or not read_parameter_files([config_file]).get("endpoint")


def bridge_files(workdir: Path, config_file: Path | None, bridge_parameters: dict | None) -> list[str]:
    """The bridge's own parameter files: ``--opcua-config``, then the stand-in's parameters."""
    files = [str(config_file)] if config_file is not None else []
    if bridge_parameters is not None:
        path = workdir / "opcua_bridge.yaml"
        path.write_text(yaml.safe_dump({"/**/plant": {"ros__parameters": bridge_parameters}}))
        files.append(str(path))
    return files


def start(stack, args: argparse.Namespace, workdir: Path, tank_file: str, run_file: Path, plant_values: dict,
          plant_files: list[str], ros_args: list[str]):
    """Start the stand-in (if needed) and the bridge as the run's ``plant`` child; returns it.
    The bridge gets the design tank (``tank_file``, the ``--params-file`` files), never the
    plant's own tank parameters: those are the stand-in's."""
    extra = None
    if needs_stand_in(args.opcua_config):
        argv, extra = stand_in(workdir, plant_values, plant_files)
        stack.spawn("opcua_stand_in", argv)
    files = [tank_file, *args.params_file, str(run_file), *bridge_files(workdir, args.opcua_config, extra)]
    return stack.start("plant", "tank_plant.opcua_bridge", ros_args + [a for f in files for a in ("--params-file", f)])


def finished(monitor, duration: float) -> bool:
    """The bridge runs until stopped: the run ends once its sample at ``duration`` is in."""
    return monitor.plant_sample is not None and monitor.plant_sample[0] >= duration
