"""``make test``'s sessions (tests/support/suite.py) hold every test of the suite exactly once:
each collected test but the soak's (``slow``) falls in one session's marker expression and in
no other, and the real-time sessions hold the ``realtime`` tests, no other."""
from __future__ import annotations

import json
import subprocess
import sys

from _pytest.mark.expression import Expression

from support.processes import REPO
from support.suite import SESSIONS

#: Prints the markers of every collected test as one JSON object (pytest's own -m is off).
COLLECT = """
import json, sys, pytest
class Markers:
    def pytest_collection_finish(self, session):
        print("MARKERS " + json.dumps({i.nodeid: sorted({m.name for m in i.iter_markers()}) for i in session.items}))
sys.exit(pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", "-m", "", "tests"], plugins=[Markers()]))
"""


def _collected() -> dict[str, set[str]]:
    proc = subprocess.run([sys.executable, "-c", COLLECT], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    line = next(line for line in proc.stdout.splitlines() if line.startswith("MARKERS "))
    return {nodeid: set(names) for nodeid, names in json.loads(line[len("MARKERS "):]).items()}


def test_every_test_in_exactly_one_session():
    tests = _collected()
    expressions = {s.name: Expression.compile(s.marker) for s in SESSIONS}
    sessions = {nodeid: [name for name, e in expressions.items() if e.evaluate(markers.__contains__)]
                for nodeid, markers in tests.items()}
    wrong = {nodeid: found for nodeid, found in sessions.items() if len(found) != ("slow" not in tests[nodeid])}
    assert not wrong, wrong
    realtime = {nodeid for nodeid, markers in tests.items() if "realtime" in markers and "slow" not in markers}
    in_realtime_sessions = {nodeid for nodeid, found in sessions.items()
                            for name in found if not next(s for s in SESSIONS if s.name == name).idle}
    assert in_realtime_sessions == realtime
    assert len(tests) > 700 and any("window" in markers for markers in tests.values())
