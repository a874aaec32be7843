"""Bring up one tank's stack as separate processes, run a scenario, record a bag.

``python -m tank_bringup_scripts.run --mode nmpc --scenario paper --clock lockstep
--duration 400 --bag DIR [--csv FILE]`` starts the recorder, the reference
publisher, the estimator, the controller and the plant, each its own process
with the packages' parameter files (the lifecycle nodes with ``autostart:=false``),
configures and then activates the lifecycle nodes through their services
(tank_bringup_scripts.lifecycle_manager; a failed transition ends the run), waits until the
graph is connected (the recorder matched, the controller has its reference), starts the plant, shows
the progress (sim time, level, flow), and at the end or on Ctrl-C / SIGTERM
stops every process (SIGINT, SIGKILL for any still running after 4.5 s) so the bag is finalized.
Exits non-zero if a node died. By default the stack runs in its own ROS domain
on this host only, in the transport (tank_bringup_scripts.discovery: UDP on 127.0.0.1 and
shared memory); ``--network-discovery`` opens it to the subnet.
"""
from __future__ import annotations

import argparse
import ctypes
import math
import gc
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from tank_bringup_scripts import secure_links, tunnel
from tank_bringup_scripts import opcua_plant
from tank_bringup_scripts.cli import add_configuration_arguments, configuration_files, parse_configuration
from tank_bringup_scripts.discovery import discovery_environment
from tank_bringup_scripts.live_options import add_live_arguments, start_live
from tank_bringup_scripts.shm import clear_stale_shared_memory
from tank_plant.modes import MODES
from tank_plant.simulator import DisturbanceProfile

CLOCK_MODES = ("lockstep", "realtime", "accelerated")
#: Wall seconds from the stop request until every child is gone (SIGKILL for the rest); the last
#: RECORDER_STOP_TIME of them are the recorder's alone, to drain and finalize the bag.
STOP_TIMEOUT = 4.5
RECORDER_STOP_TIME = 1.5
#: A child still running at its stop deadline first gets SIGUSR1 (a node then writes the
#: stacks of its threads to its log, see tank_plant.ros.runner), this many wall seconds before
#: the deadline, then SIGKILL.
STACK_DUMP_WAIT = 0.2
#: Wall seconds between two looks at the stopping children.
STOP_POLL = 0.02
DEFAULT_DOMAIN_ID = 42
#: Lockstep: wall seconds the plant waits for a sample's command and the controller for a
#: sample's estimate before going on without it.
LOCKSTEP_PATIENCE = 10.0
#: Lockstep: the executor of the plant, the estimator and the controller. The loop passes one
#: message at a time from node to node, nothing comes in from outside at a rate, and no wall-clock
#: deadline is at stake, so the faster EventsExecutor (tank_plant.ros.runner.events_executor)
#: serves it; on wall time the nodes keep the SingleThreadedExecutor.
LOCKSTEP_EXECUTOR = "events"
#: Topics each node publishes: the recorder waits for them before the plant starts.
NODE_TOPICS = {
    "reference_publisher": [],
    "estimator": ["state_estimate", "level_estimate", "disturbance_estimate", "/diagnostics"],
    "controller": ["inlet_flow", "predicted_level", "controller_mode"],
    "plant": ["level", "true_level", "applied_inlet_flow"],
}
#: The lifecycle nodes of the stack by ``--plant``, in the order they are configured and activated.
MANAGED_NODES = {"sim": ("estimator", "controller"), "opcua": ("plant", "estimator", "controller")}


def _die_with_parent() -> None:
    """In the child: get SIGINT when the run script dies, so no node is orphaned."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGINT)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    log: Path
    stopping: bool = False
    killed: bool = False  # SIGKILL after it outlived its stop deadline
    lines: list[str] = field(default_factory=list)

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


class Stack:
    """The child processes of one run."""

    def __init__(self, logdir: Path, env: dict[str, str],
                 child_env: Callable[[int], dict[str, str]] | None = None) -> None:
        # child_env(n): the environment of the n-th child (1, 2, ...), else ``env`` for all
        self.logdir, self.env, self.child_env = logdir, env, child_env
        self.children: list[Child] = []

    def start(self, name: str, module: str, ros_args: list[str], watch_stdout: bool = False,
              options: list[str] = ()) -> Child:
        """``python -m module [options] --ros-args ros_args`` as child ``name``."""
        return self.spawn(name, [sys.executable, "-m", module, *options, "--ros-args", *ros_args], watch_stdout)

    def spawn(self, name: str, argv: list[str], watch_stdout: bool = False) -> Child:
        """``argv`` as child ``name``: output to logdir/<name>.log, stdout lines also kept with ``watch_stdout``."""
        log = self.logdir / f"{name}.log"
        handle = open(log, "w")
        env = self.env if self.child_env is None else self.child_env(len(self.children) + 1)
        process = subprocess.Popen(
            argv, stdout=subprocess.PIPE if watch_stdout else handle, stderr=handle, env=env,
            start_new_session=True, preexec_fn=_die_with_parent, text=True,
        )
        child = Child(name, process, log)
        if watch_stdout:
            threading.Thread(target=self._pump, args=(child, handle), daemon=True).start()
        self.children.append(child)
        return child

    @staticmethod
    def _pump(child: Child, handle) -> None:
        for line in child.process.stdout:
            child.lines.append(line.rstrip("\n"))
            handle.write(line)
            handle.flush()

    def dead(self) -> list[Child]:
        return [c for c in self.children if not c.stopping and c.process.poll() is not None]

    @staticmethod
    def stop(children: list[Child], deadline: float, idle: Callable[[float], None] = time.sleep) -> None:
        """SIGINT to every child at once; SIGKILL to those still running at ``deadline``, each
        asked for its threads' stacks (SIGUSR1) STACK_DUMP_WAIT s before. While they stop,
        ``idle(seconds)`` runs (the run script's own node spins, so that it acknowledges what
        they publish last: a node waits for its acknowledgements)."""
        for child in children:
            child.stopping = True
            if child.process.poll() is None:
                child.process.send_signal(signal.SIGINT)
        def running() -> list[Child]:
            return [c for c in children if c.process.poll() is None]

        while running() and time.monotonic() < deadline - STACK_DUMP_WAIT:
            idle(STOP_POLL)
        for child in running():
            child.process.send_signal(signal.SIGUSR1)
        while running() and time.monotonic() < deadline:
            idle(STOP_POLL)
        for child in running():
            child.killed = True
            child.process.kill()
        for child in children:
            child.process.wait()

    def stop_all(self, idle: Callable[[float], None] = time.sleep) -> None:
        """Every child is gone within STOP_TIMEOUT s, also when one hangs: the nodes first, all
        at once, then the recorder, so it records what they published last."""
        deadline = time.monotonic() + STOP_TIMEOUT
        nodes = [c for c in self.children if c.name != "recorder"]
        self.stop(nodes, deadline - RECORDER_STOP_TIME, idle)
        self.stop([c for c in self.children if c.name == "recorder"], deadline, idle)


def stack_environment(domain_id: int | None, localhost_only: bool) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else env.get("ROS_DOMAIN_ID", DEFAULT_DOMAIN_ID))
    # explicit both ways: an exported range or profile must neither open the stack to the
    # network nor silently defeat --network-discovery
    env.update(discovery_environment(network=not localhost_only))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def clear_stale_domain(env: dict[str, str]) -> None:
    """Remove the shared-memory files of the domain of ``env`` that no live process holds (a
    killed run leaves them, see tank_bringup_scripts.shm), saying so on stderr."""
    domain = int(env["ROS_DOMAIN_ID"])
    removed = clear_stale_shared_memory(domain)
    if removed:
        print(f"removed {len(removed)} shared-memory files of ROS domain {domain} that no process holds "
              f"(left by a killed process): {' '.join(removed)}", file=sys.stderr, flush=True)


def run_parameters(args: argparse.Namespace, config, bag: Path | None) -> dict:
    """The parameters of this run, per node, as a ROS parameter file."""
    sim_time = args.clock != "realtime"
    s, sc = config.settings, config.scenario
    # the nodes that must subscribe to every topic before the plant starts: the recorder, and
    # those of --wait-for-subscriber (each node's first messages reach them too)
    subscribers = (["recorder"] if bag is not None else []) + (["live"] if args.live else []) + args.wait_for_subscriber
    nodes = {
        "/**": {"use_sim_time": sim_time, "autostart": False},  # the lifecycle manager brings them up
        "/**/plant": {
            "use_sim_time": False, "clock_mode": args.clock, "real_time_factor": float(args.rate),
            "initial_level": sc.initial_level, "disturbance": sc.disturbance,
            "disturbance_start": sc.disturbance_start, "noise_std": sc.noise_std, "seed": sc.seed,
            **disturbance_profile_parameters(sc.disturbance_profile),
            "stop_time": float(sc.duration), "lockstep.autostart": False,
            "lockstep.wait_for_subscribers": list(subscribers) or [""],
        },
        "/**/estimator": {"estimator.method": config.estimator},
        "/**/controller": {"mode": args.mode, "mpc.horizon": s.N, "mpc.weight_tracking": s.Q_x,
                           "mpc.weight_input_rate": s.Q_u, **operator_parameters(sc.operator)},
        "/**/reference_publisher": {"scenario.reference_times": [float(t) for t in sc.reference.times],
                                    "scenario.reference_levels": [float(v) for v in sc.reference.levels]},
    }
    if subscribers:
        for node in ("estimator", "controller"):  # their first messages reach the subscribers too
            nodes[f"/**/{node}"]["wait_for_subscribers"] = list(subscribers)  # a copy: no YAML alias
    if bag is not None:
        waits = [t for node in NODE_TOPICS.values() for t in node if not (args.plant == "opcua" and t == "true_level")]
        if args.clock != "realtime":
            waits.append("/clock")
        nodes["/**/recorder"] = {"bag": str(bag), "wait_for": waits, "use_sim_time": sim_time}
    if args.clock == "lockstep":
        # Lockstep is deterministic only while no wall-clock wait runs out: on a loaded machine
        # a node may need longer than the interactive defaults for its message of a sample.
        nodes["/**/plant"]["lockstep.step_timeout"] = LOCKSTEP_PATIENCE
        nodes["/**/controller"]["estimate_wait"] = LOCKSTEP_PATIENCE
        nodes["/**/estimator"]["input_wait"] = LOCKSTEP_PATIENCE
    return {name: {"ros__parameters": values} for name, values in nodes.items()}


def node_parameter_files(args: argparse.Namespace, config, run_file: Path) -> dict[str, list[str]]:
    """The parameter files of each node, in the order they apply: tank.yaml, the node's
    package file, the ``--params-file`` files, the plant's own tank parameters (plant-model
    mismatch: the plant's only), the run's file."""
    files = configuration_files(args.params_file, args.scenario)
    package = {"recorder": [], "reference_publisher": [files["scenario"][0]], "estimator": [files["estimator"][0]],
               "controller": [files["controller"][0]], "plant": [str(Path(files["tank"][0]).with_name("plant.yaml"))],
               "live": [files["controller"][0]]}
    return {node: [files["tank"][0], *own, *args.params_file, *(config.plant_files if node == "plant" else []),
                   str(run_file)] for node, own in package.items()}


def disturbance_profile_parameters(profile: DisturbanceProfile) -> dict[str, list[float]]:
    """The plant node's ``disturbance_profile.*`` parameters (ROS has no empty arrays: an
    empty profile is the zero one at t = 0)."""
    times, values = (list(profile.times), list(profile.values)) if profile.times else ([0.0], [0.0])
    return {"disturbance_profile.times": times, "disturbance_profile.values": values}


def operator_parameters(actions) -> dict[str, list]:
    """The controller's ``operator.*`` parameters of the scenario's operator actions (none: an
    empty mode, ROS has no empty arrays)."""
    if not actions:
        return {"operator.times": [0.0], "operator.modes": [""], "operator.manual_flows": [0.0]}
    return {"operator.times": [a.t for a in actions], "operator.modes": [a.mode for a in actions],
            "operator.manual_flows": [0.0 if math.isnan(a.manual_flow) else a.manual_flow for a in actions]}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="run", description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=MODES, default="nmpc")
    parser.add_argument("--clock", choices=CLOCK_MODES, default="lockstep")
    parser.add_argument("--rate", type=float, default=10.0, help="real-time factor of --clock accelerated")
    parser.add_argument("--bag", type=Path, help="record the run into this rosbag2 directory (MCAP)")
    parser.add_argument("--csv", type=Path, help="write the samples in the columns of the offline simulate (needs --bag)")
    parser.add_argument("--namespace", default="/tank", help="namespace of the tank's nodes")
    parser.add_argument("--domain-id", type=int, help=f"ROS_DOMAIN_ID (default: the environment's, else {DEFAULT_DOMAIN_ID})")
    parser.add_argument("--network-discovery", action="store_true",
                        help="discover peers on the network too (default: localhost only)")
    parser.add_argument("--wait-for-subscriber", action="append", default=[], metavar="NODE",
                        help="lockstep, accelerated: start the plant only once the node named NODE (e.g. your own "
                             "recorder or monitor) subscribes to every topic of the plant, the estimator "
                             "and the controller; may be repeated")
    parser.add_argument("--timeout", type=float, default=120.0, help="wall seconds allowed for start-up")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    add_live_arguments(parser)
    add_configuration_arguments(parser)
    opcua_plant.add_arguments(parser)
    secure_links.add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, config = parse_configuration(parser, argv)
    opcua_plant.check_arguments(parser, args)
    if args.csv and not args.bag:
        parser.error("--csv needs --bag (the samples are read back from the bag)")
    if args.bag and args.bag.exists():
        parser.error(f"--bag {args.bag} exists already; rosbag2 bags are never overwritten")
    env = stack_environment(args.domain_id, not args.network_discovery)
    clear_stale_domain(env)
    workdir = Path(tempfile.mkdtemp(prefix="tank_run_"))
    links = tunnel.start_from_arguments(parser, args, env, workdir)  # --keys: this host's TLS links
    env = env if links is None else links.enter(env)
    os.environ.update(env)  # this process's own node joins the same domain
    run_file = workdir / "run.yaml"
    run_file.write_text(yaml.safe_dump(run_parameters(args, config, args.bag)))
    node_files = node_parameter_files(args, config, run_file)
    common = ["-r", f"__ns:={args.namespace}"]

    def params(node: str) -> list[str]:
        return [arg for f in node_files[node] for arg in ("--params-file", f)]

    from tank_bringup_scripts.lifecycle_manager import LifecycleManager, TransitionFailed  # rclpy only from here on
    from tank_bringup_scripts.monitor import Monitor, StopRequested

    stack = Stack(workdir, env, None if links is None else links.environment)
    monitor = None  # created once the children start: its rclpy start-up overlaps theirs
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    t_wall = time.monotonic()
    try:
        recorder = None
        if args.bag:
            args.bag.parent.mkdir(parents=True, exist_ok=True)
            recorder = stack.start("recorder", "tank_bringup_scripts.recorder", common + params("recorder"),
                                   watch_stdout=True)
        stack.start("reference_publisher", "tank_bringup_scripts.reference_publisher",
                    common + params("reference_publisher"))
        loop = ["--executor", LOCKSTEP_EXECUTOR] if args.clock == "lockstep" else []
        stack.start("estimator", "tank_estimator.estimator_node", common + params("estimator"), options=loop)
        stack.start("controller", "tank_mpc.controller_node", common + params("controller"), options=loop)
        live = start_live(stack, args, [args.namespace], common + params("live")) if args.live else None
        if args.plant == "opcua":
            plant = opcua_plant.start(stack, args, workdir, node_files["plant"][0], run_file,
                                      run_parameters(args, config, args.bag)["/**/plant"]["ros__parameters"],
                                      config.plant_files, common)
        else:
            plant = stack.start("plant", "tank_plant.plant_node", common + params("plant"), options=loop)
        monitor = Monitor(args.namespace, quiet=args.quiet)

        def check() -> None:
            if stop["signal"] is not None:
                raise StopRequested(f"signal {signal.Signals(stop['signal']).name}")
            dead = [c for c in stack.dead() if not (c is plant and c.process.returncode == 0)]
            if dead:
                raise RuntimeError("; ".join(f"node '{c.name}' died (exit code {c.process.returncode}):\n{c.tail()}" for c in dead))

        deadline = time.monotonic() + args.timeout
        try:
            LifecycleManager(monitor.node, MANAGED_NODES[args.plant], monitor.spin, check).bring_up(deadline)
        except TransitionFailed as exc:
            child = next(c for c in stack.children if c.name == exc.node)
            raise RuntimeError(f"{exc}:\n{child.tail()}") from None
        monitor.wait_until(lambda: (recorder is None or "recorder ready" in recorder.lines) and monitor.stack_ready
                           and (live is None or any(line.startswith("live ready") for line in live.lines)),
                           check, deadline, "the stack to connect")
        if args.clock != "realtime":
            monitor.start_plant(check, deadline)
        monitor.progress(lambda: plant.process.poll() is not None or (
            args.plant == "opcua" and opcua_plant.finished(monitor, config.scenario.duration)),
            check, config.scenario.duration, every_sample=args.clock == "realtime")
        if plant.process.poll() not in (0, None):
            raise RuntimeError(f"node 'plant' died (exit code {plant.process.returncode}):\n{plant.tail()}")
        print(f"run finished: {config.scenario.duration:.0f} s of plant time in {time.monotonic() - t_wall:.1f} s wall "
              f"({args.mode}, {args.clock})", flush=True)
    except StopRequested as exc:
        print(f"run stopped: {exc}", file=sys.stderr, flush=True)
        code = 130 if stop["signal"] == signal.SIGINT else 143
    except (RuntimeError, TimeoutError) as exc:
        print(f"run failed: {exc}", file=sys.stderr, flush=True)
        code = 1
    finally:
        if monitor is None:
            stack.stop_all()
        else:
            stack.stop_all(monitor.spin)
            monitor.close()
            gc.freeze()  # as the nodes do (tank_plant.ros.runner.run_nodes): the exit need not collect the imports
        if links is not None:
            links.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    unclean = [c for c in stack.children if c.process.returncode not in (0, -signal.SIGINT, 130)]
    if unclean and code == 0:
        print("run failed: " + "; ".join(
            f"{c.name} exited with {c.process.returncode}" + (
                f" (killed: still running at its stop deadline, {STOP_TIMEOUT:g} s at most after SIGINT; its "
                f"threads' stacks end its log {c.log})" if c.killed else "") for c in unclean), file=sys.stderr)
        code = 1
    print(f"node logs: {workdir}", file=sys.stderr, flush=True)
    if args.bag:
        print(f"bag: {args.bag}", flush=True)
    if code == 0 and args.csv:
        from tank_bringup_scripts.bag_io import read_closed_loop

        read_closed_loop(args.bag, args.namespace, config.params.T_s).write_csv(args.csv)
        print(f"csv: {args.csv}", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
