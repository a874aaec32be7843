"""``--live [PORT]`` and ``--allow-control`` of ``run`` and ``fleet``: the live server
(:mod:`tank_bringup_scripts.live`) started with the stack as one more child process. No rclpy
here: the run scripts import it before they start their children."""
from __future__ import annotations

import argparse

#: The Foxglove app's default port; the faceplate page is served on the next one.
DEFAULT_PORT = 8765


def add_live_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--live", nargs="?", type=int, const=DEFAULT_PORT, metavar="PORT",
                        help=f"start the live Foxglove server and the faceplate page with the stack (port {DEFAULT_PORT}"
                             ", the page on PORT + 1; 127.0.0.1 only)")
    parser.add_argument("--allow-control", action="store_true",
                        help="with --live: clients may publish setpoints and set the controller's parameters")


def start_live(stack, args: argparse.Namespace, namespaces: list[str], ros_args: list[str]):
    """The live node as child ``live`` of ``stack`` (its stdout watched: it says 'live ready')."""
    options = ["--namespace", *namespaces, "--port", str(args.live), *(["--allow-control"] if args.allow_control else [])]
    return stack.start("live", "tank_bringup_scripts.live", ros_args, watch_stdout=True, options=options)
