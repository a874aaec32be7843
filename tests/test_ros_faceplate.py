"""The faceplate page in a real browser (Debian's chromium, headless, driven by Playwright)
against a live accelerated run with ``--live --allow-control``: it shows the level within 1 mm
of the true level of the same sample, a setpoint typed into it becomes the controller's
reference, the selector switches the controller to LMPC, and manual mode with 0.03 m^3/s makes
the plant apply 0.03. A screenshot of the page is written next to the test's logs (and to
$FACEPLATE_SCREENSHOT when set: docs/faceplate.png is made so)."""
from __future__ import annotations

import math
import os
import shutil
import sys
from pathlib import Path

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64

from support.foxglove_client import FoxgloveClient, free_port
from support.probe import Probe
from support.processes import NodeProcess, wait_for

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = [pytest.mark.ros, pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason=(
    "Debian's chromium is not installed (as root: apt-get update && apt-get install -y chromium; .ci/run does it)"))]

NS = "/tank"
T_S = 2.0
SETPOINT = 1.3
MANUAL_FLOW = 0.03


def test_faceplate_in_a_browser(ros_env, tmp_path):
    from playwright.sync_api import sync_playwright

    port = free_port()
    run = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--quiet", "--clock", "accelerated", "--rate",
                       "5", "--duration", "100000", "--live", str(port), "--allow-control",
                       "--domain-id", ros_env["ROS_DOMAIN_ID"]], ros_env, tmp_path / "run.log")
    probe = Probe(ros_env)
    probe.subscribe("/diagnostics", DiagnosticArray)
    probe.subscribe(f"{NS}/applied_inlet_flow", Float64)
    client = None
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=90)
        client.wait_channels([f"{NS}/true_level"])
        client.subscribe([f"{NS}/true_level"])

        def controller(key):
            samples = [s for s in probe.statuses(f"{NS}/controller") if "t_s" in s]
            return samples[-1][key] if samples else None

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1320, "height": 620})
            page.goto(f"http://127.0.0.1:{port + 1}/")
            page.wait_for_function("document.getElementById('connection').textContent === 'connected'", timeout=60_000)
            page.wait_for_function("Number.isFinite(parseFloat(document.getElementById('level').dataset.level))",
                                   timeout=60_000)
            # the level shown is the true level of its sample (no noise: measured = true), within 1 mm
            wait_for(lambda: len(client.decoded(f"{NS}/true_level")) > 0, 30, "a true level through the server")
            level = float(page.get_attribute("#level", "data-level"))
            shown_at = float(page.get_attribute("#level", "data-time"))
            def true_levels():
                return [(t / 1e9, m.data) for t, m in client.decoded(f"{NS}/true_level")]
            wait_for(lambda: any(t >= shown_at for t, _ in true_levels()), 10, "the true level of the page's sample")
            t_true, true = min(true_levels(), key=lambda tm: abs(tm[0] - shown_at))
            assert abs(t_true - shown_at) < T_S / 2, (t_true, shown_at)  # the same sample
            assert abs(level - true) <= 1e-3, (level, true)

            page.fill("#setpoint", str(SETPOINT))
            page.click("#setpoint-form button")
            wait_for(lambda: controller("reference_m") == str(SETPOINT), 30, "the typed setpoint as the reference")
            assert controller("reference_source") == "setpoint"

            page.select_option("#mode-select", "lmpc")
            wait_for(lambda: controller("mode") == "lmpc", 30, "the controller in LMPC")

            page.select_option("#mode-select", "manual")
            wait_for(lambda: controller("mode") == "manual", 30, "the controller in manual")
            page.fill("#manual-flow", str(MANUAL_FLOW))
            page.click("#manual-form button")
            wait_for(lambda: any(m.data == MANUAL_FLOW for m in probe.messages(f"{NS}/applied_inlet_flow")), 60,
                     "the plant to apply the manual flow")
            page.wait_for_function(f"parseFloat(document.getElementById('flow').dataset.flow) === {MANUAL_FLOW}",
                                   timeout=30_000)
            assert page.text_content("#mode") == "manual"
            shot = tmp_path / "faceplate.png"
            page.screenshot(path=str(shot))
            if os.environ.get("FACEPLATE_SCREENSHOT"):
                shutil.copy(shot, os.environ["FACEPLATE_SCREENSHOT"])
            browser.close()
        assert run.alive(), run.output()[-3000:]
        assert math.isfinite(level)
        print(f"page level {level:.6f} m at {shown_at} s; screenshot {shot}")
    finally:
        if client is not None:
            client.close()
        probe.close()
        run.stop()
