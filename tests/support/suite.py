"""``make test``: the whole suite as two pytest sessions at once, so that both cores work.

* The tests marked ``realtime`` (wall-clock deadlines, real-time windows, timeouts that
  count wall seconds) run one after another at the machine's normal priority, with their
  output on this terminal: they see the machine as a serial run gives it to them.
* All other tests (pure Python, lockstep and sim-time runs, packaging) run beside them in a
  second session under the ``SCHED_IDLE`` policy (``chrt --idle 0``, which any user may
  set for his own processes; their children inherit it), their output shown when they are
  done. Linux gives such a process a CPU only when no normal one wants it, and a normal
  process that wakes up takes the CPU from it at once, so these tests use the time the
  real-time ones leave without delaying them. (At ``nice 10`` instead, three real-time
  tests missed their deadlines in one run.)

Each session gets its own ROS domains (``support.processes.next_domain_id`` reserves each
domain with a lock file), ``PYTEST_ARGS`` are passed to both (a ``-m`` among them joined to
each session's own), and the exit status is the first failing session's (pytest's 5, "no
tests collected", is an error only when both collected none).

Usage: ``python tests/support/suite.py [PYTEST_ARGS...]``.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: The two sessions: name and marker expression (``slow`` stays out, as pytest.ini says).
SESSIONS = (("realtime", "realtime and not slow"), ("other", "not realtime and not slow"))
#: pytest's exit status when it collected no test.
NO_TESTS = 5

REPO = Path(__file__).resolve().parents[2]


def _background() -> None:
    """In the child of the background session, before it runs pytest: SCHED_IDLE."""
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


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


def main(args: list[str]) -> int:
    start = time.monotonic()
    (fg_name, fg_marker), (bg_name, bg_marker) = SESSIONS
    with tempfile.TemporaryFile("w+") as bg_output:
        background = subprocess.Popen(_pytest(bg_marker, args), cwd=REPO, stdout=bg_output,
                                      stderr=subprocess.STDOUT, preexec_fn=_background)
        try:
            print(f"== {fg_name} tests (normal priority; the {bg_name} tests run beside them under "
                  "SCHED_IDLE, their output follows)", flush=True)
            fg_code = subprocess.call(_pytest(fg_marker, args), cwd=REPO)
            fg_wall = time.monotonic() - start
            bg_code = background.wait()
        except BaseException:
            background.terminate()
            background.wait()
            raise
        bg_output.seek(0)
        print(f"\n== {bg_name} tests", flush=True)
        sys.stdout.write(bg_output.read())
    wall = time.monotonic() - start
    print(f"\n== suite: {fg_name} tests exit {fg_code} ({fg_wall:.0f} s), {bg_name} tests exit {bg_code}; "
          f"{wall:.0f} s in all", flush=True)
    codes = [fg_code, bg_code]
    if all(code == NO_TESTS for code in codes):
        print("ERROR: pytest collected no tests", file=sys.stderr)
        return 1
    failed = [code for code in codes if code not in (0, NO_TESTS)]
    return failed[0] if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
