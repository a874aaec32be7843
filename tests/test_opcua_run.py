"""``run --plant opcua`` without an endpoint: the run starts the PLC stand-in with fresh
certificates, the bridge instead of the simulated plant, records a bag; the identification
reads that bag and finds the stand-in's tank."""
import sys

import pytest

from support.processes import NodeProcess
from tank_bringup_scripts.identify import main as identify_main, read_bag
from tank_plant.model import load_tank_parameters

pytestmark = [pytest.mark.ros, pytest.mark.realtime, pytest.mark.window]


def test_run_plant_opcua_closes_the_loop_through_the_stand_in_and_its_bag_identifies_the_tank(tmp_path, ros_env):
    bag = tmp_path / "bag"
    run = NodeProcess([sys.executable, "-m", "tank_bringup_scripts.run", "--plant", "opcua", "--clock", "realtime",
                       "--duration", "60", "--step-times", "4", "--levels", "0.4", "1.2", "--bag", str(bag),
                       "--domain-id", ros_env["ROS_DOMAIN_ID"]], ros_env, tmp_path / "run.log", capture=True)
    try:
        code = run.wait(240)
    finally:
        run.stop()
    output = run.output()
    assert code == 0, output[-4000:]
    assert "run finished: 60 s of plant time" in output
    logs = next(line.split("node logs: ")[1] for line in output.splitlines() if "node logs: " in line)
    assert "stand-in ready" in open(f"{logs}/opcua_stand_in.log").read()
    assert "connected to opc.tcp://127.0.0.1:" in open(f"{logs}/plant.log").read()

    tank = load_tank_parameters()
    (record,) = read_bag(bag, "/tank", tank.T_s)
    assert len(record.t) >= 25  # 60 s at 2 s: the bridge's samples, none lost
    assert record.level[0] == pytest.approx(0.4, abs=1e-3) and record.level[-1] > 1.0  # the step, closed by the NMPC
    out = tmp_path / "tank_identified.yaml"
    assert identify_main([str(bag), "--out", str(out), "--fit", "valve_coefficient", "--holdout", "0.4"]) == 0
    identified = load_tank_parameters(str(out))
    # The stand-in's tank is the design one, without noise; 60 s of wall-clock data: each command
    # reaches the valve a few ms after its sample instant and the level tag is refreshed every 50 ms,
    # so the record is not the exact sampled model.
    # measured: 0.07448 and 0.07413, -0.7 and -1.2 %; the offline targets (0.5 %) are test_identification's
    assert identified.k_v == pytest.approx(tank.k_v, rel=3e-2)
