"""Faults with real processes: nodes killed with SIGKILL (and restarted), solver failures
injected at run time, the run script stopped with SIGINT / SIGTERM / SIGKILL, the
recorder killed.

The single-node faults run a lockstep stack started node by node
(:class:`LockstepStack`), the run-script faults ``python -m tank_bringup_scripts.run``
in the test's domain, its children found with psutil before the fault.
"""
from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from std_msgs.msg import Float64

from support.limits import CONTROLLER_DEFAULTS, ERROR, H_MAX, OK, PLANT_DEFAULTS, T_S, VALVE, WARN, assert_flows_safe, steady_flow
from support.probe import Probe
from support.processes import NodeProcess, wait_for
from support.stacks import LockstepStack

pytestmark = pytest.mark.ros

#: The steady-state flow of the plant's h(0): the input before the first command [m^3/s].
Q_0 = steady_flow(PLANT_DEFAULTS["initial_level"])
T_S_NS = round(T_S * 1e9)


@pytest.fixture
def stack_factory(ros_env, tmp_path):
    stacks = []

    def make(**kw) -> LockstepStack:
        stacks.append(LockstepStack(ros_env, tmp_path, **kw))
        return stacks[-1]

    yield make
    for s in stacks:
        s.close()


# -- single nodes ------------------------------------------------------------------------------

@pytest.mark.realtime
def test_estimator_killed_and_restarted(stack_factory):
    """SIGKILL of the estimator while the tank fills towards 1.2 m: the controller keeps
    commanding every sample, goes ERROR 'estimate stale' (after estimate_timeout of plant
    time, controller.yaml) and moves at the rate limit to the flow that holds the reference; a new
    estimator brings the level back to within 1 cm of the reference."""
    stack = stack_factory(levels=[1.2])
    wait_for(lambda: stack.levels()[-1] > 0.8, 120, "the level to pass 0.8 m")
    killed_at = stack.samples()
    stack.processes["estimator"].kill9()
    t_kill = time.monotonic()
    stack.wait_samples(killed_at + 12)
    restarted_at = stack.samples()
    t_restart = time.monotonic()
    stack.restart("estimator", {"use_sim_time": True})

    def settled():
        levels = stack.levels()
        return len(levels) > restarted_at + 10 and all(abs(h - 1.2) < 0.01 for h in levels[-10:])
    wait_for(settled, 120, "the level back within 1 cm of 1.2 m for 10 samples")
    back_at = stack.samples()
    stack.wait_samples(back_at + 5)

    assert stack.processes["controller"].alive() and stack.processes["plant"].alive()
    assert_flows_safe(stack.flows(), initial=Q_0)
    assert max(stack.levels()) <= H_MAX
    # a command for every sample: the plant never went on without one
    assert "no command within" not in stack.processes["plant"].output()
    # Keyed to the controller's own account of each sample (the age of the estimate it used),
    # not to when the probe happened to receive the statuses.
    samples = stack.controller_samples()
    age = [float(s["estimate_age_s"]) for s in samples]
    first = next(i for i, s in enumerate(samples) if s["level"] == ERROR)
    end = next((i for i in range(first, len(samples)) if samples[i]["level"] != ERROR), len(samples))
    stale = samples[first:end]
    assert len(stale) >= 6 and all(s["message"] == "safe input: estimate stale" for s in stale), "; ".join(
        f"t={s['t_s']} {s['level']} {s['message']} age={s['estimate_age_s']} wall={s['wall'] - t_kill:.2f}"
        for s in samples[max(first - 3, 0):end + 2]) + f"; restart at {t_restart - t_kill:.2f} s after the kill"
    assert samples[first]["wall"] > t_kill and end < len(samples), "stale before the kill, or never recovered"
    held = first
    while held > 0 and age[held - 1] > 0.5 * T_S:  # samples solved with the last estimate before it went stale
        held -= 1
    timeout = CONTROLLER_DEFAULTS["estimate_timeout"]
    assert all(a <= timeout for a in age[held:first]) and age[first] > timeout, age[held - 1:first + 1]
    late = math.ceil(timeout / T_S)
    assert first - held <= late, f"stale later than estimate_timeout ({late} samples): ages {age[held:first + 1]}"
    flows = [float(s["inlet_flow_m3s"]) for s in stale]
    target = steady_flow(1.2) - float(stale[-1]["disturbance_estimate_m3s"])
    assert abs(flows[-1] - target) < 1e-9, (flows, target)
    after = [s for s in samples if s["wall"] > t_restart][-10:]
    assert all(s["level"] == OK and s["message"] == "optimal" for s in after), \
        [(s["level"], s["message"], s["estimate_age_s"]) for s in after]
    print(f"estimator killed at sample {killed_at}, restarted at {restarted_at}, level within 1 cm "
          f"from sample {back_at - 10}")


@pytest.mark.realtime
def test_controller_killed_plant_goes_failsafe(stack_factory):
    """SIGKILL of the controller while the tank fills at q_max with an inflow disturbance of
    0.03 m^3/s (held, that flow would overflow the tank): the plant holds the last command
    for command_timeout (plant.yaml), then sets the valve to failsafe_flow and says so on
    /diagnostics (failsafe_active); the level never exceeds h_max.

    Everything is keyed to the plant's own account: its per-sample status (sample k,
    failsafe_active, valve flow) and its applied_inlet_flow of each sample, all seen by
    the probe from the plant's first sample on."""
    stack = stack_factory(levels=[1.9], plant={"disturbance": 0.03})
    wait_for(lambda: stack.levels()[-1] > 1.3, 120, "the level to pass 1.3 m")
    stack.processes["controller"].kill9()
    # without a controller each sample waits lockstep.step_timeout for its command: shorten the wait
    assert stack.probe.set_parameters("/tank/plant", {"lockstep.step_timeout": 0.2})[0].successful
    wait_for(lambda: any(s["failsafe_active"] == "True" for s in stack.plant_samples()), 60,
             "the plant's failsafe_active on /diagnostics")
    engaged = next(s for s in stack.plant_samples() if s["failsafe_active"] == "True")
    first_failsafe = int(engaged["sample"])
    stack.wait_samples(first_failsafe + 6)

    # Every command the controller sent, one per sample from sample 0 on: the plant never went
    # on without one before the kill (a timeout is logged with its sample time, at most 1/s).
    # The last one the plant got is the sample before its first timeout. The probe has each of
    # them (the controller's writer numbers its messages 1, 2, ...: no gap, none lost) and may
    # have one more, published as the SIGKILL came (it reached one reader, not the other):
    # then that one is the writer's next number after the plant's last.
    received = stack.probe.received("/tank/inlet_flow")
    commands = [r.msg.data for r in received]
    assert [r.sequence for r in received] == list(range(1, len(received) + 1)), [r.sequence for r in received]
    timeouts = [float(t) for t in re.findall(r"no command within \S+ s at t = (\S+) s", stack.processes["plant"].output())]
    assert timeouts, "the plant went on without a command after the kill and said so"
    last = round(timeouts[0] / T_S) - 1  # the sample of the plant's last command
    assert len(commands) - 1 - last in (0, 1), (last, len(commands), timeouts)

    plant = stack.plant_samples()
    assert [int(s["sample"]) for s in plant] == list(range(len(plant)))
    held = plant[last + 1:first_failsafe]
    assert first_failsafe - last == round(VALVE.command_timeout / T_S), (last, first_failsafe)
    assert all(s["failsafe_active"] == "False" and float(s["inlet_flow_m3s"]) == commands[last] for s in held), held
    assert all(s["failsafe_active"] == "True" and float(s["inlet_flow_m3s"]) == VALVE.failsafe_flow
               for s in plant[first_failsafe:]), plant[first_failsafe:]
    assert engaged["level"] == WARN and engaged["message"] == "fail-safe flow: no command", engaged
    # applied_inlet_flow of sample k: the mean over [t_{k-1}, t_k]; the valve switched at t_{first_failsafe}
    applied = stack.applied_flows()
    assert applied[last + 1:first_failsafe + 1] == [commands[last]] * (first_failsafe - last), applied[last:]
    assert set(applied[first_failsafe + 1:]) == {VALVE.failsafe_flow}, applied[first_failsafe:]
    levels = stack.levels()
    assert max(levels) <= H_MAX and levels[-1] < max(levels[last:])
    assert stack.processes["plant"].alive() and stack.processes["estimator"].alive()
    assert_flows_safe(commands, initial=applied[0])  # the valve's resting flow with the disturbance


def test_solver_failure_falls_back(stack_factory):
    """nmpc.max_iterations = 1 at run time makes the NMPC fail every sample of the transient:
    the controller applies the shifted previous plan, then the LMPC; with lmpc.max_iterations
    = 1 too it holds the last input. A bounded, rate-limited input is published every sample,
    each fallback is reported (WARN) on /diagnostics; restoring the limits recovers."""
    stack = stack_factory(levels=[1.5])
    stack.wait_samples(5)
    probe = stack.probe
    assert probe.set_parameters("/tank/controller", {"nmpc.max_iterations": 1})[0].successful
    n = stack.samples()
    stack.wait_samples(n + 15)
    assert probe.set_parameters("/tank/controller", {"lmpc.max_iterations": 1})[0].successful
    n = stack.samples()
    stack.wait_samples(n + 8)
    assert all(r.successful for r in probe.set_parameters(
        "/tank/controller", {"nmpc.max_iterations": 100, "lmpc.max_iterations": 20000}))
    n = stack.samples()
    stack.wait_samples(n + 8)

    samples = stack.controller_samples()
    statuses = [s["status"] for s in samples]
    for fallback in ("fallback: shifted previous plan", "fallback: lmpc", "fallback: hold previous input"):
        assert fallback in statuses, statuses
    for s in samples:
        if s["status"].startswith("fallback"):
            assert s["level"] == WARN and s["message"] == s["status"], s
    assert int(samples[-1]["fallbacks"]) >= 20
    assert statuses[-3:] == ["optimal"] * 3, statuses
    # an input every sample (the last sample's may still be on its way), none lost, none unsafe
    received = stack.probe.received("/tank/inlet_flow")
    assert [r.sequence for r in received] == list(range(1, len(received) + 1)), [r.sequence for r in received]
    assert len(received) >= stack.samples() - 1
    assert_flows_safe(stack.flows(), initial=Q_0)
    assert "no command within" not in stack.processes["plant"].output()


# -- the run script ------------------------------------------------------------------------------

class Run:
    """``python -m tank_bringup_scripts.run`` in the test's domain with a bag, long enough not
    to end by itself; its children (the nodes) found before any fault."""

    def __init__(self, env, tmp_path: Path, duration: float = 4000.0) -> None:
        self.bag = tmp_path / "bag"
        self.domain = int(env["ROS_DOMAIN_ID"])
        self.process = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--duration", str(duration),
                                    "--bag", str(self.bag), "--domain-id", str(self.domain), "--quiet"],
                                   env, tmp_path / "run.log")
        try:
            self.probe = Probe(env)
        except BaseException:
            self.process.stop()
            raise
        self.probe.subscribe("/tank/true_level", Float64)
        self.probe.subscribe("/tank/inlet_flow", Float64)

    def wait_samples(self, n: int, timeout: float = 120.0) -> None:
        wait_for(lambda: self.probe.count("/tank/true_level") >= n or not self.process.alive(), timeout,
                 f"{n} samples of the run")
        assert self.process.alive(), self.process.output()[-3000:]

    def children(self) -> dict[str, psutil.Process]:
        out = {}
        for child in psutil.Process(self.process.pid).children():  # the nodes, not a compiler a node runs
            module = next((a for a in child.cmdline() if a.startswith("tank_")), "")
            out[module.split(".")[-1]] = child
        return out

    def close(self) -> None:
        try:
            self.probe.close()
        finally:
            self.process.stop()


@pytest.fixture
def run_factory(ros_env, tmp_path):
    runs = []

    def make(**kw) -> Run:
        runs.append(Run(ros_env, tmp_path, **kw))
        return runs[-1]

    yield make
    for r in runs:
        r.close()
        for child in psutil.Process().children(recursive=True):  # nothing of the run may be left behind
            if any("tank_" in a for a in child.cmdline()):
                child.kill()


def _exit_times(children: dict[str, psutil.Process], t0: float, timeout: float) -> dict[str, float]:
    """Seconds after ``t0`` at which each child is gone (or a zombie); missing if not within ``timeout``."""
    out: dict[str, float] = {}
    while len(out) < len(children) and time.monotonic() - t0 < timeout:
        for name, child in children.items():
            if name in out:
                continue
            try:
                gone = child.status() == psutil.STATUS_ZOMBIE
            except psutil.NoSuchProcess:
                gone = True
            if gone:
                out[name] = time.monotonic() - t0
        time.sleep(0.01)
    return out


def _assert_no_orphans(children: dict[str, psutil.Process]) -> None:
    for name, child in children.items():
        try:
            alive = child.status() != psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            alive = False
        assert not alive, f"{name} (pid {child.pid}) still running"


def _bag_counts(bag: Path) -> dict[str, int]:
    from tank_bringup_scripts.bag_io import message_counts

    return {topic: n for topic, (_, n) in message_counts(bag).items()}


def _bag_values(bag: Path, topic: str) -> list[float]:
    from rosbags.rosbag2 import Reader
    from tank_bringup_scripts.bag_io import TYPESTORE

    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return [TYPESTORE.deserialize_cdr(raw, c.msgtype).data for c, _, raw in reader.messages(connections=connections)]


NODES = {"recorder", "reference_publisher", "estimator_node", "controller_node", "plant_node"}


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_run_script_signal_stops_everything_and_finalizes_the_bag(run_factory, signum):
    run = run_factory()
    run.wait_samples(40)
    children = run.children()
    assert set(children) == NODES, children
    before = [m.data for m in run.probe.messages("/tank/true_level")]
    flows_before = run.probe.count("/tank/inlet_flow")
    t0 = time.monotonic()
    run.process.signal(signum)
    exits = _exit_times(children, t0, 10.0)
    code = run.process.wait(10)
    assert set(exits) == NODES and max(exits.values()) <= 5.0, exits
    assert code == (130 if signum == signal.SIGINT else 143), run.process.output()[-2000:]
    _assert_no_orphans(children)
    assert (run.bag / "metadata.yaml").is_file()
    counts = _bag_counts(run.bag)
    assert counts["/tank/true_level"] >= len(before) and counts["/tank/inlet_flow"] >= flows_before, counts
    assert _bag_values(run.bag, "/tank/true_level")[:len(before)] == before
    print(f"{signal.Signals(signum).name}: children exited after {exits} s; bag {counts['/tank/true_level']} samples")


def test_run_script_signal_with_a_hung_node(run_factory):
    """A node that cannot react to SIGINT (stopped with SIGSTOP, as one stuck in a long C call)
    is killed; every child is still gone within 5 s and the bag finalized."""
    run = run_factory()
    run.wait_samples(20)
    children = run.children()
    children["controller_node"].suspend()
    before = run.probe.count("/tank/true_level")
    t0 = time.monotonic()
    run.process.signal(signal.SIGINT)
    exits = _exit_times(children, t0, 15.0)
    code = run.process.wait(15)
    assert set(exits) == NODES and max(exits.values()) <= 5.0, exits
    assert code == 130
    _assert_no_orphans(children)
    assert (run.bag / "metadata.yaml").is_file()
    assert _bag_counts(run.bag)["/tank/true_level"] >= before


def test_run_script_killed_leaves_no_orphans(run_factory):
    """SIGKILL of the run script itself: its children get SIGINT from the kernel
    (PR_SET_PDEATHSIG), exit within 5 s, and the recorder still finalizes the bag."""
    run = run_factory()
    run.wait_samples(20)
    children = run.children()
    t0 = time.monotonic()
    run.process.kill9()
    exits = _exit_times(children, t0, 10.0)
    assert set(exits) == NODES and max(exits.values()) <= 5.0, exits
    _assert_no_orphans(children)
    assert (run.bag / "metadata.yaml").is_file()
    assert _bag_counts(run.bag)["/tank/true_level"] >= 20


@pytest.mark.parametrize("node", ["estimator_node", "controller_node"])
def test_run_script_reports_a_dead_node(run_factory, node):
    run = run_factory()
    run.wait_samples(20)
    children = run.children()
    t0 = time.monotonic()
    children[node].kill()
    code = run.process.wait(15)
    elapsed = time.monotonic() - t0
    name = node.removesuffix("_node")
    output = run.process.output()
    assert code != 0 and f"node '{name}' died (exit code -9)" in output, output[-2000:]
    assert elapsed < 8.0, f"the run script took {elapsed:.1f} s to notice and stop"
    _assert_no_orphans(children)
    assert (run.bag / "metadata.yaml").is_file()


def test_recorder_killed_bag_recovered(run_factory, tmp_path):
    """SIGKILL of the recorder: the run script reports it and stops; the MCAP file written up
    to the last flush is recovered by the report, which says how many messages it recovered,
    at least every message published up to 1 s (two flush periods) before the kill."""
    run = run_factory()
    run.wait_samples(60)
    first = run.probe.received("/tank/true_level")[0].wall
    wait_for(lambda: time.monotonic() - first > 2.5, 10, "2.5 s of samples")
    children = run.children()
    t_kill = time.monotonic()
    children["recorder"].kill()
    published = [r.msg.data for r in run.probe.received("/tank/true_level") if r.wall < t_kill - 1.0]
    code = run.process.wait(15)
    assert code != 0 and "node 'recorder' died (exit code -9)" in run.process.output()
    _assert_no_orphans(children)
    assert not (run.bag / "metadata.yaml").exists()
    report = subprocess.run([sys.executable, "-m", "tank_bringup_scripts.report", str(run.bag)],
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr[-2000:]
    line = next((x for x in report.stdout.splitlines() if "recovered" in x), "")
    assert "no metadata.yaml" in line, report.stdout
    recovered = int(line.split("recovered ")[1].split()[0])
    assert recovered > 0
    bag = run.bag.with_name(run.bag.name + "_recovered")
    values = _bag_values(bag, "/tank/true_level")
    assert values[:len(published)] == published, (len(values), len(published))
    assert sum(_bag_counts(bag).values()) == recovered
    # the recovered MCAP, read as Foxglove reads it: the same samples, still stamped by sample (t_k)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with next(bag.glob("*.mcap")).open("rb") as f:
        true_level = [(m.log_time, ros.data) for _, c, m, ros in
                      make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/tank/true_level"])]
    assert [data for _, data in true_level] == values
    assert [log for log, _ in true_level] == [k * T_S_NS for k in range(len(values))]
    again = subprocess.run([sys.executable, "-m", "tank_bringup_scripts.report", str(run.bag)],
                           capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and f"using the copy recovered before: {bag}" in again.stdout, again.stdout
    print(f"recorder killed after {len(published)}+ samples: {recovered} messages recovered, "
          f"{len(values)} true_level samples")


def test_stop_asks_a_child_that_outlives_its_deadline_for_its_stacks_then_kills_it(tmp_path):
    """The run script's stop policy (``Stack.stop``, no ROS): a child that ignores SIGINT gets
    SIGUSR1 STACK_DUMP_WAIT s before the deadline (a node then writes its threads' stacks to
    its log) and SIGKILL at the deadline; a child that stops on SIGINT is left alone."""
    from tank_bringup_scripts.run import STACK_DUMP_WAIT, Stack

    stack = Stack(tmp_path, dict(os.environ))
    hung = stack.spawn("hung", [sys.executable, "-c",
                                "import faulthandler, signal, sys, time\n"
                                "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                                "faulthandler.register(signal.SIGUSR1, all_threads=True)\n"
                                "print('ready', file=sys.stderr, flush=True)\n"
                                "time.sleep(60)\n"])
    # Python leaves SIGINT ignored if its parent ignored it (a background job of a shell): the
    # polite child stops on SIGINT whatever it inherited.
    polite = stack.spawn("polite", [sys.executable, "-c",
                                    "import signal, sys, time\n"
                                    "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
                                    "print('ready', file=sys.stderr, flush=True)\n"
                                    "time.sleep(60)\n"])
    wait_for(lambda: all("ready" in c.log.read_text() for c in (hung, polite)), 30, "both children")
    start = time.monotonic()
    Stack.stop([hung, polite], start + 1.0)
    elapsed = time.monotonic() - start
    assert hung.killed and hung.process.returncode == -signal.SIGKILL
    assert not polite.killed and polite.process.returncode == -signal.SIGINT
    assert "most recent call first" in hung.log.read_text(), hung.log.read_text()
    assert 1.0 - STACK_DUMP_WAIT <= elapsed < 1.5, elapsed
