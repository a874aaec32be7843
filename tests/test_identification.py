"""Identification from recorded data (python -m tank_bringup_scripts.identify), offline: the
excitation scenario closed by the NMPC on the mismatch plant (k_v -15 %, R2 -10 %), its flows
replayed through the simulator with a 1 mm level sensor, identified, and the NMPC with the
identified model against the NMPC that knows the plant."""
import math

import numpy as np
import pytest
import yaml

from tank_bringup_scripts.cli import parse_configuration
from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.identification import Record
from tank_bringup_scripts.identify import main as identify_main
from tank_bringup_scripts.metrics import compute_metrics
from tank_bringup_scripts.scenario import library_scenario
from tank_bringup_scripts.simulate import build_parser
from tank_plant.model import load_tank_parameters
from tank_plant.params import package_config
from tank_plant.process import PlantProcess, ValveSettings

MISMATCH = str(package_config("tank_bringup_scripts", "plant_mismatch.yaml"))
NOISE = 0.001


def measured(flows, t, plant_params, h0, initial_flow, noise=NOISE, seed=3):
    """The levels a sensor with ``noise`` [m] measures on the plant under the flows ``flows``
    (flows[k] from t[k] on)."""
    plant = PlantProcess(plant_params, h0, ValveSettings(initial_flow, 1e9, 0.0), noise_std=noise, seed=seed)
    levels = []
    for k, tk in enumerate(t):
        levels.append(plant.sample(tk).measured_level)
        plant.command(float(flows[k]), tk)
    return np.array(levels)


def write_csv(path, t, level, flow):
    with open(path, "w") as handle:
        handle.write("t_s,level_m,inlet_flow_m3s\n")
        for row in zip(t, level, flow):
            handle.write(",".join(repr(float(v)) for v in row) + "\n")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    _, config = parse_configuration(build_parser(), ["--scenario", "identification", "--plant-params-file", MISMATCH])
    loop = run_closed_loop("nmpc", config.scenario, config.params, config.settings, config.tuning,
                           plant_params=config.plant_params)
    levels = measured(loop.inlet_flow, loop.t, config.plant_params, config.scenario.initial_level, loop.initial_flow)
    path = tmp_path_factory.mktemp("identification") / "experiment.csv"
    write_csv(path, loop.t, levels, loop.inlet_flow)
    return config, loop, path


def _identified(out):
    values = yaml.safe_load(out.read_text())["/**"]["ros__parameters"]
    comments = {line.split(":")[0].strip(): float(line.split("±")[1].split()[0])
                for line in out.read_text().splitlines() if "±" in line and not line.startswith("#")}
    return values["tank"], comments


def test_identification_scenario_excites_the_tank_within_its_constraints(experiment):
    config, loop, _ = experiment
    p = config.params
    assert config.scenario.duration == pytest.approx(1200.0) and config.scenario.noise_std == NOISE
    assert np.all(loop.inlet_flow >= p.q_min - 1e-9) and np.all(loop.inlet_flow <= p.q_max + 1e-9)
    assert np.all(np.abs(np.diff(loop.inlet_flow)) <= config.settings.dq_max + 1e-9)
    assert loop.level.min() < 0.45 and loop.level.max() > 1.6  # the level spans the tank


def test_mismatch_plant_identified_within_targets_with_intervals_covering_the_truth(experiment, tmp_path, capsys):
    config, _, path = experiment
    out = tmp_path / "tank_identified.yaml"
    assert identify_main([str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "valve_coefficient" in printed and "95 %" in printed and "validation RMS" in printed
    tank, half = _identified(out)
    truth = config.plant_params
    k_v, R2 = tank["valve_coefficient"], tank["radius_bottom"]
    assert abs(k_v - truth.k_v) <= 0.005 * truth.k_v, k_v
    assert abs(R2 - truth.R2) <= 0.02 * truth.R2, R2
    assert abs(k_v - truth.k_v) <= half["valve_coefficient"], (k_v, half)
    assert abs(R2 - truth.R2) <= half["radius_bottom"], (R2, half)
    assert tank["radius_top"] == config.params.R1 and tank["height"] == config.params.h_max  # not fitted
    rms = float(out.read_text().split("residual RMS ")[1].split()[0]) * 1e-3
    assert 0.8 * NOISE < rms < 1.2 * NOISE  # the residual is the sensor's noise: the model fits
    assert (tmp_path / "tank_identified.png").stat().st_size > 10_000
    # the identified file is a tank.yaml the stack loads
    identified = load_tank_parameters(str(out))
    assert identified.k_v == k_v and identified.T_s == config.params.T_s


def test_nmpc_with_the_identified_model_within_one_percent_of_the_iae_of_the_true_model(experiment, tmp_path):
    config, _, path = experiment
    out = tmp_path / "tank_identified.yaml"
    assert identify_main([str(path), "--out", str(out)]) == 0
    identified = load_tank_parameters(str(out))
    paper = library_scenario("paper")

    def iae(design):
        loop = run_closed_loop("nmpc", paper, design, config.settings, config.tuning, plant_params=config.plant_params)
        return compute_metrics(loop.t, loop.reference, loop.level, loop.inlet_flow, loop.solve_time, design,
                               config.settings, loop.initial_flow).iae

    true_iae, identified_iae, design_iae = iae(config.plant_params), iae(identified), iae(config.params)
    assert abs(identified_iae - true_iae) <= 0.01 * true_iae, (identified_iae, true_iae)
    # The NMPC's disturbance estimate absorbs most of a model error: the design model (k_v +17.6 %,
    # R2 +11 % off the plant) is itself within 0.9 % (27.876 against 28.115). The identified
    # model must come much closer than that.
    assert abs(identified_iae - true_iae) < 0.1 * abs(design_iae - true_iae), (identified_iae, true_iae, design_iae)


def test_data_that_does_not_excite_a_parameter_is_refused_by_name(experiment, tmp_path, capsys):
    config, loop, _ = experiment
    p = config.plant_params
    t = loop.t[:300]
    steady = np.full(t.size, float(p.k_v * math.sqrt(0.8)))  # the flow holding 0.8 m: one steady state
    path = tmp_path / "steady.csv"
    write_csv(path, t, measured(steady, t, p, 0.8, steady[0]), steady)
    out = tmp_path / "never.yaml"
    assert identify_main([str(path), "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert "does not excite" in err and "valve_coefficient" in err and "radius_bottom" in err
    assert not out.exists()
    # one small step: the flow varies, the level stays near 0.8 m, so the area's shape is unseen
    small = steady.copy()
    small[100:] += 0.002
    path = tmp_path / "small.csv"
    write_csv(path, t, measured(small, t, p, 0.8, small[0]), small)
    assert identify_main([str(path), "--out", str(out), "--fit", "valve_coefficient", "radius_bottom",
                          "radius_top"]) == 3
    err = capsys.readouterr().err
    assert "radius_top" in err and not out.exists()


def test_bad_records_are_refused_with_the_reason():
    t = np.arange(20) * 2.0
    with pytest.raises(ValueError, match="uniform"):
        Record(np.delete(t, 5), np.ones(19), np.ones(19))
    with pytest.raises(ValueError, match="non-finite"):
        Record(t, np.r_[np.ones(19), math.nan], np.ones(20))
    with pytest.raises(ValueError, match="at least 10"):
        Record(t[:5], np.ones(5), np.ones(5))
    with pytest.raises(ValueError, match="leaves 16 to fit and 4 to validate"):
        Record(t, np.ones(20), np.ones(20)).split(0.2)


def test_several_records_the_last_validates(experiment, tmp_path, capsys):
    config, loop, path = experiment
    rows = path.read_text().splitlines()
    first, second = tmp_path / "first.csv", tmp_path / "second.csv"
    first.write_text("\n".join(rows[:401]) + "\n")  # header and 400 samples
    second.write_text("\n".join([rows[0], *rows[401:]]) + "\n")  # the other 200, with their own start
    out = tmp_path / "tank_identified.yaml"
    assert identify_main([str(first), str(second), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "on 400 samples" in printed and "on 200 samples not fitted" in printed
    validation = float(printed.split("validation RMS ")[1].split()[0]) * 1e-3
    assert 0.8 * NOISE < validation < 1.5 * NOISE  # the model predicts data it did not see to the noise
    tank, _ = _identified(out)
    assert abs(tank["valve_coefficient"] - config.plant_params.k_v) <= 0.005 * config.plant_params.k_v
