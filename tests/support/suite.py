"""``make test``: the whole suite as three pytest sessions at once, so that both cores work.

* The tests marked ``realtime`` (wall-clock deadlines, real-time windows, timeouts that
  count wall seconds) run one after another at the machine's normal priority, with their
  output on this terminal: they see the machine as a serial run gives it to them, with
  one exception:
* the ``realtime`` tests also marked ``window`` (most of their wall time one long real-time
  window that no CPU can shorten: the live server's 60 s of load, the 60 s OPC UA run,
  the 10 s PLC outage; a third of a core on average and no start-up of many processes at
  once, measured in docs/testing.md) run one after another in a second session at normal
  priority beside them, their output shown when they are done.
* All other tests (pure Python, lockstep and sim-time runs, packaging) run beside them in a
  third session under the ``SCHED_IDLE`` policy (``chrt --idle 0``, which any user may
  set for his own processes; their children inherit it) and, where the cgroup ``cpu``
  controller can be written (root), all in one cgroup (:class:`IdleGroup`: each node
  process is in an autogroup of its own, and SCHED_IDLE alone does not hold those back),
  their output shown when they are done. Linux gives a SCHED_IDLE process a CPU only when
  no normal one of its group wants it, and the group weighs as one process against the
  real-time sessions' processes, so these tests use mostly the time the real-time ones
  leave. (At ``nice 10`` instead, three real-time tests missed their deadlines in one run.)

Each session gets its own ROS domains (``support.processes.next_domain_id`` reserves each
domain with a lock file), ``PYTEST_ARGS`` are passed to every session (a ``-m`` among them
joined to each session's own), and the exit status is the first failing session's (pytest's
5, "no tests collected", is an error only when all collected none). The suite ends with each
session's exit status and wall time.

Usage: ``python tests/support/suite.py [PYTEST_ARGS...]``.
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

#: pytest's exit status when it collected no test.
NO_TESTS = 5

REPO = Path(__file__).resolve().parents[2]


@dataclass(frozen=True)
class Session:
    name: str
    marker: str  # its tests (``slow`` stays out, as pytest.ini says)
    idle: bool  # under SCHED_IDLE, else at normal priority


#: The sessions, the first one's output on the terminal; together they hold every test once.
SESSIONS = (
    Session("realtime", "realtime and not window and not slow", idle=False),
    Session("realtime window", "realtime and window and not slow", idle=False),
    Session("other", "not realtime and not slow", idle=True),
)


class IdleGroup:
    """A cgroup (v1 ``cpu`` controller, its default weight) for the idle session and all its
    children, so that the whole session weighs as one process against the real-time ones.
    SCHED_IDLE alone does not hold them back: with ``sched_autogroup_enabled`` (the default)
    every process that starts a session of its own, as each node process does
    (``Stack.spawn``), gets an autogroup of its own, and the scheduler shares the CPU fairly
    between the groups first: a SCHED_IDLE busy loop in its own session took half a core
    from a normal one (measured here: 1.5 s of 3 s each), so the idle session weighed as
    many processes as it had nodes. ``cpu.idle`` instead starved it: the run script's 4.5 s
    stop deadline ran out in two of its tests. Without the controller (not root, cgroup v2
    only): None, SCHED_IDLE alone."""

    ROOT = Path("/sys/fs/cgroup/cpu")
    SHARES = 1024  # an autogroup's weight: the session as one process

    def __init__(self) -> None:
        self.path = self.ROOT / f"tank_suite_idle_{os.getpid()}"
        self.path.mkdir()
        (self.path / "cpu.shares").write_text(str(self.SHARES))

    @classmethod
    def make(cls) -> "IdleGroup | None":
        try:
            return cls()
        except OSError:
            return None

    def enter(self) -> None:
        """In a child before it runs pytest: into the group (its children inherit it)."""
        (self.path / "cgroup.procs").write_text(str(os.getpid()))

    def remove(self) -> None:
        try:
            self.path.rmdir()
        except OSError as exc:  # a process of the session outlived it
            print(f"warning: {self.path} not removed: {exc}", file=sys.stderr)


def _background(group: IdleGroup | None) -> Callable[[], None]:
    """What the child of an idle session does before it runs pytest: SCHED_IDLE, in ``group``."""
    def enter() -> None:
        if group is not None:
            group.enter()
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    return enter


def _split_marker(args: list[str]) -> tuple[str | None, list[str]]:
    """The ``-m EXPR`` of PYTEST_ARGS (the last one, as pytest takes it) and the other arguments."""
    marker, rest, items = None, [], iter(args)
    for arg in items:
        if arg == "-m":
            marker = next(items, "")
        elif arg.startswith("-m") and not arg.startswith("--"):
            marker = arg[2:]
        else:
            rest.append(arg)
    return marker, rest


def _pytest(marker: str, args: list[str]) -> list[str]:
    """pytest on tests/ with ``marker`` and, from ``args`` (PYTEST_ARGS), its own ``-m``
    joined to it with ``and``, e.g. ``-m 'not ros'`` runs the pure tests of each session."""
    user_marker, rest = _split_marker(args)
    if user_marker:
        marker = f"({user_marker}) and ({marker})"
    return [sys.executable, "-m", "pytest", "-q", "tests", "-m", marker, *rest]


class _Running:
    """One session's pytest process, its exit status and its wall time once it ends."""

    def __init__(self, session: Session, args: list[str], start: float, output=None,
                 group: IdleGroup | None = None) -> None:
        self.session, self.output, self.wall = session, output, None
        self.process = subprocess.Popen(_pytest(session.marker, args), cwd=REPO, stdout=output,
                                        stderr=None if output is None else subprocess.STDOUT,
                                        preexec_fn=_background(group) if session.idle else None)
        self._waiter = threading.Thread(target=self._wait, args=(start,), daemon=True)
        self._waiter.start()

    def _wait(self, start: float) -> None:
        self.process.wait()
        self.wall = time.monotonic() - start

    def join(self) -> int:
        self._waiter.join()
        return self.process.returncode

    def terminate(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
        self.process.wait()


def main(args: list[str]) -> int:
    start = time.monotonic()
    foreground, *others = SESSIONS
    group = IdleGroup.make()
    idle = "SCHED_IDLE" + ("" if group is None else ", all of it in one cgroup")
    with contextlib.ExitStack() as files:
        if group is not None:
            files.callback(group.remove)
        outputs = [files.enter_context(tempfile.TemporaryFile("w+")) for _ in others]
        background = [_Running(s, args, start, output, group) for s, output in zip(others, outputs)]
        try:
            names = " and the ".join(f"{s.name} tests ({idle if s.idle else 'normal priority'})" for s in others)
            print(f"== {foreground.name} tests (normal priority; the {names} run beside them, their output "
                  "follows)", flush=True)
            running = _Running(foreground, args, start)
            codes = [running.join(), *(b.join() for b in background)]
        except BaseException:
            for b in background:
                b.terminate()
            raise
        for b in background:
            b.output.seek(0)
            print(f"\n== {b.session.name} tests", flush=True)
            sys.stdout.write(b.output.read())
    wall = time.monotonic() - start
    summary = ", ".join(f"{r.session.name} tests exit {code} ({r.wall:.0f} s)"
                        for r, code in zip([running, *background], codes))
    print(f"\n== suite: {summary}; {wall:.0f} s in all", flush=True)
    if all(code == NO_TESTS for code in codes):
        print("ERROR: pytest collected no tests", file=sys.stderr)
        return 1
    failed = [code for code in codes if code not in (0, NO_TESTS)]
    return failed[0] if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
