"""Core: the scenario library, plant-model mismatch, the disturbance profile and the offline
comparison (no ROS)."""
import argparse
import json
import math

import numpy as np
import pytest
import yaml

from tank_bringup_scripts import compare, run, simulate
from tank_bringup_scripts.cli import add_configuration_arguments, load_configuration
from tank_bringup_scripts.closed_loop import run_closed_loop
from tank_bringup_scripts.metrics import compute_metrics
from tank_bringup_scripts.scenario import library_scenario, paper_scenario, scenario_names
from tank_estimator.estimators import make_estimators
from tank_estimator.pairing import SamplePairing
from tank_mpc.supervisor import ControllerSupervisor
from tank_plant.model import TankParameters, load_tank_parameters
from tank_plant.modes import MODES
from tank_plant.params import package_config, read_parameter_files
from tank_plant.simulator import DisturbanceProfile, IntegratorSettings, TankSimulator

LIBRARY = ('paper', 'bottom', 'mismatch', 'noise', 'disturbance', 'identification')
MISMATCH_FILE = str(package_config('tank_bringup_scripts', 'plant_mismatch.yaml'))
PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'
OFFSET_TOLERANCE = 1e-3  # [m] at the end of each plateau


def configuration(*argv):
    parser = argparse.ArgumentParser()
    add_configuration_arguments(parser)
    return load_configuration(parser.parse_args(list(argv)))


@pytest.fixture(scope='module')
def library():
    """Every library scenario with every mode, offline, once for the module."""
    out = {}
    for name in LIBRARY:
        config = configuration('--scenario', name)
        out[name] = (config, {mode: run_closed_loop(mode, config.scenario, config.params, config.settings,
                                                    config.tuning, plant_params=config.plant_params)
                              for mode in MODES})
    return out


def reference_of(scenario):
    return list(scenario.reference.times), list(scenario.reference.levels)


def metrics_of(config, result):
    return compute_metrics(result.t, result.reference, result.level, result.inlet_flow, result.solve_time,
                           config.params, config.settings, result.initial_flow)


def plateau_ends(config):
    """The sample at the end of each plateau of the reference: the last one before the
    controller's preview (N samples) sees the next step; the last sample for the last one."""
    T_s, N = config.params.T_s, config.settings.N
    steps = [int(round(t / T_s)) for t in config.scenario.reference.times[1:]]
    return [k - N + 1 for k in steps] + [config.scenario.samples(config.params) - 1]


# -- the library ---------------------------------------------------------------------------

def test_the_library_has_its_six_scenarios_paper_first():
    assert scenario_names()[0] == 'paper'
    assert set(scenario_names()) == set(LIBRARY)


def test_paper_is_the_shipped_scenario():
    shipped, paper = paper_scenario(), library_scenario('paper')
    assert (paper.initial_level, reference_of(paper), paper.duration, paper.noise_std, paper.disturbance_at(100.0)) == \
        (shipped.initial_level, reference_of(shipped), shipped.duration, shipped.noise_std, shipped.disturbance_at(100.0))
    assert paper.plant_parameters_file() is None


def test_scenario_definitions():
    paper = paper_scenario()
    bottom = library_scenario('bottom')
    assert bottom.initial_level == 1.6 and list(bottom.reference.levels) == [1.6, 0.1, 0.05]
    noise = library_scenario('noise')
    assert noise.noise_std == 0.005 and reference_of(noise) == reference_of(paper)
    mismatch = library_scenario('mismatch')
    assert reference_of(mismatch) == reference_of(paper) and mismatch.noise_std == 0.0
    disturbance = library_scenario('disturbance')
    assert reference_of(disturbance) == reference_of(paper)
    profile = disturbance.disturbance_profile
    assert sorted(set(np.abs(np.diff([0.0, *profile.values])))) == [0.01]  # every step is +-0.01 m^3/s
    assert max(profile.values) == 0.01 and min(profile.values) == -0.01
    bounds = [0.0, *paper.reference.times[1:], disturbance.duration]
    for t in profile.times:  # during a plateau: >= 60 s after a reference step, >= 40 s before the next
        assert any(a + 60.0 <= t <= b - 40.0 for a, b in zip(bounds, bounds[1:])), t


def test_mismatch_plant_differs_from_the_design_model_in_k_v_and_R2_only():
    config = configuration('--scenario', 'mismatch')
    design, plant = config.params, config.plant_params
    assert design == load_tank_parameters()
    assert plant.k_v == pytest.approx(0.85 * design.k_v, rel=1e-12)
    assert plant.R2 == pytest.approx(0.9 * design.R2, rel=1e-12)
    assert plant.replace(k_v=design.k_v, R2=design.R2) == design


@pytest.mark.parametrize('name', LIBRARY)
def test_every_scenario_runs_offline_with_every_mode(library, name):
    config, results = library[name]
    n = config.scenario.samples(config.params)
    assert n == int(round(config.scenario.duration / config.params.T_s))
    for mode, result in results.items():
        assert len(result.t) == n, mode
        assert np.all(result.success), (mode, sorted(set(result.status)))
        assert np.all(np.isfinite(result.level)) and np.all(np.isfinite(result.inlet_flow))
        assert metrics_of(config, result).violations == 0, mode


def test_bottom_nmpc_tracks_better_than_lmpc(library):
    config, results = library['bottom']
    iae = {mode: metrics_of(config, results[mode]).iae for mode in ('nmpc', 'lmpc')}
    assert iae['nmpc'] < iae['lmpc'], iae


@pytest.mark.parametrize('mode', MODES)
def test_mismatch_every_mode_is_offset_free(library, mode):
    config, results = library['mismatch']
    result = results[mode]
    ends = plateau_ends(config)
    errors = np.abs(result.reference[ends] - result.level[ends])
    assert len(ends) == 3 and np.all(errors <= OFFSET_TOLERANCE), dict(zip(result.t[ends], errors))


def test_mismatch_matters(library):
    """Without the disturbance estimate the plateaus would be off: the estimate is far from 0."""
    config, results = library['mismatch']
    for mode, result in results.items():
        end = plateau_ends(config)[1]  # the 1.6 m plateau
        assert abs(result.disturbance_estimate[end]) > 5e-3, mode


def test_disturbance_scenario_rejects_each_step(library):
    config, results = library['disturbance']
    profile = config.scenario.disturbance_profile
    k_end = config.scenario.samples(config.params) - 1
    for mode, result in results.items():
        assert abs(result.level[k_end] - result.reference[k_end]) <= OFFSET_TOLERANCE, mode
        k_on = int(profile.times[2] / config.params.T_s)  # -0.01 on the last plateau
        assert np.min(result.level[k_on:k_on + 15]) < result.reference[k_on] - 5e-3, mode  # it is felt


# -- plant-model mismatch: the plant only --------------------------------------------------

def test_plant_params_file_gives_the_plant_only_offline():
    config = configuration('--plant-params-file', MISMATCH_FILE)
    design, plant = config.params, config.plant_params
    assert design == load_tank_parameters() and plant == configuration('--scenario', 'mismatch').plant_params
    scenario = paper_scenario().with_overrides(duration=120.0)
    mode = 'lmpc'
    result = run_closed_loop(mode, scenario, design, config.settings, config.tuning, plant_params=plant)
    T_s = design.T_s
    # The plant: the levels are those of a tank with the plant's parameters, not the design model's.
    replay = {name: TankSimulator(p, scenario.initial_level) for name, p in (('plant', plant), ('design', design))}
    levels = {name: [] for name in replay}
    for u in result.inlet_flow:
        for name, sim in replay.items():
            levels[name].append(sim.h)
            sim.step(u, T_s)
    np.testing.assert_array_equal(result.level, levels['plant'])
    assert np.max(np.abs(result.level - np.array(levels['design']))) > 1e-2
    # The estimator and the controller: the design model's, fed with what the plant reported.
    pairing = SamplePairing(design, make_estimators(design, config.tuning, 'ekf'))
    supervisor = ControllerSupervisor(design, config.settings, mode)
    supervisor.set_reference(scenario.reference)
    assert result.initial_flow == pytest.approx(plant.k_v * math.sqrt(scenario.initial_level), rel=1e-12)  # at rest
    applied = [result.initial_flow, *result.inlet_flow[:-1]]
    for k in range(len(result.t)):
        pairing.applied_flow(applied[k])
        decision = supervisor.step(result.t[k], pairing.level(result.level[k]).estimate)
        assert (decision.level_estimate, decision.disturbance_estimate) == \
            (result.level_estimate[k], result.disturbance_estimate[k])
        assert decision.u == result.inlet_flow[k]


def test_plant_params_file_wins_over_the_scenario_plant(tmp_path):
    other = tmp_path / 'plant.yaml'
    other.write_text('/**:\n  ros__parameters:\n    tank:\n      valve_coefficient: 0.07\n')
    config = configuration('--scenario', 'mismatch', '--plant-params-file', str(other))
    assert config.plant_params == load_tank_parameters().replace(k_v=0.07)
    assert config.plant_files == [str(other)]


@pytest.mark.parametrize('scenario_args', [['--plant-params-file', MISMATCH_FILE], ['--scenario', 'mismatch']])
def test_run_gives_the_plant_file_to_the_plant_node_only(tmp_path, scenario_args):
    args = run.build_parser().parse_args(['--mode', 'lmpc', *scenario_args])
    config = load_configuration(args)
    run_file = tmp_path / 'run.yaml'
    run_file.write_text(json.dumps(run.run_parameters(args, config, None)))  # JSON is YAML
    files = run.node_parameter_files(args, config, run_file)
    assert set(files) == {'recorder', 'reference_publisher', 'estimator', 'controller', 'plant', 'live'}
    shipped = load_tank_parameters()
    for node, paths in files.items():
        tank = TankParameters.from_mapping(read_parameter_files(paths, node))
        if node == 'plant':
            assert tank == config.plant_params != shipped
            assert paths.index(MISMATCH_FILE) == len(paths) - 2  # after tank.yaml and the others, before the run's
        else:
            assert tank == shipped, node
            assert MISMATCH_FILE not in paths, node
    assert not any(name in values for name in (setting.name for setting in TankParameters.table().values())
                   for values in (read_parameter_files([run_file], n) for n in files))


def test_run_parameters_carry_the_disturbance_profile(tmp_path):
    args = run.build_parser().parse_args(['--scenario', 'disturbance'])
    config = load_configuration(args)
    plant = run.run_parameters(args, config, None)['/**/plant']['ros__parameters']
    assert plant['disturbance_profile.times'] == [200.0, 250.0, 380.0, 440.0]
    assert plant['disturbance_profile.values'] == [0.01, 0.0, -0.01, 0.0]
    assert plant['stop_time'] == 500.0
    paper = run.run_parameters(run.build_parser().parse_args([]), configuration(), None)['/**/plant']
    assert paper['ros__parameters']['disturbance_profile.values'] == [0.0]  # the zero profile, no empty array


def test_run_wait_for_subscriber_holds_the_plant_estimator_and_controller(tmp_path):
    """--wait-for-subscriber NODE (and the recorder of --bag): the plant starts, and the estimator
    and the controller say outputs_connected, only once NODE subscribes to what each publishes,
    so NODE gets the first sample's estimate and flow too; without either, nobody waits."""
    args = run.build_parser().parse_args(['--wait-for-subscriber', 'topic_echo'])
    values = {n: v['ros__parameters'] for n, v in run.run_parameters(args, load_configuration(args), tmp_path / 'bag').items()}
    assert values['/**/plant']['lockstep.wait_for_subscribers'] == ['recorder', 'topic_echo']
    assert '&' not in yaml.safe_dump(values), 'rcl refuses YAML aliases in a params file'
    for node in ('estimator', 'controller'):
        assert values[f'/**/{node}']['wait_for_subscribers'] == ['recorder', 'topic_echo'], node
    args = run.build_parser().parse_args([])
    values = {n: v['ros__parameters'] for n, v in run.run_parameters(args, load_configuration(args), None).items()}
    assert values['/**/plant']['lockstep.wait_for_subscribers'] == ['']
    assert 'wait_for_subscribers' not in values['/**/controller'] and 'wait_for_subscribers' not in values['/**/estimator']


def test_a_plant_file_with_other_than_tank_parameters_is_refused(tmp_path, capsys):
    bad = tmp_path / 'plant.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    sample_time: 1.0\n    tank:\n      valve_coefficient: 0.07\n')
    with pytest.raises(SystemExit) as info:
        simulate.main(['--plant-params-file', str(bad), '--csv', str(tmp_path / 'x.csv'), '--duration', '4'])
    assert info.value.code == 2
    assert 'only tank.* parameters, got sample_time' in capsys.readouterr().err
    assert not (tmp_path / 'x.csv').exists()


def test_unknown_scenario_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        simulate.main(['--scenario', 'moon', '--csv', str(tmp_path / 'x.csv')])
    assert info.value.code == 2
    assert "invalid choice: 'moon'" in capsys.readouterr().err


# -- the disturbance profile ---------------------------------------------------------------

def test_disturbance_profile_is_piecewise_constant():
    d = DisturbanceProfile((10.0, 20.0, 30.0), (0.01, 0.0, -0.01))
    assert [d(t) for t in (0.0, 9.99, 10.0, 19.9, 20.0, 30.0, 1e6)] == [0.0, 0.0, 0.01, 0.01, 0.0, -0.01, -0.01]
    assert DisturbanceProfile()(5.0) == 0.0


def test_scenario_disturbance_is_the_step_plus_the_profile():
    s = paper_scenario().with_overrides(disturbance=0.002, disturbance_start=15.0,
                                        disturbance_profile=DisturbanceProfile((10.0, 20.0), (0.01, 0.0)))
    assert [s.disturbance_at(t) for t in (5.0, 10.0, 15.0, 20.0)] == [0.0, 0.01, 0.012, 0.002]


@pytest.mark.parametrize('times, values, message', [
    ((1.0, 2.0), (0.01,), 'same length, got 2 and 1'),
    ((2.0, 1.0), (0.01, 0.0), 'strictly increasing'),
    ((1.0, 1.0), (0.01, 0.0), 'strictly increasing'),
    ((-1.0,), (0.01,), 'finite and >= 0'),
    ((1.0,), (math.nan,), 'values must be finite'),
])
def test_bad_disturbance_profile(times, values, message):
    with pytest.raises(ValueError, match=message):
        DisturbanceProfile(times, values)


def test_bad_disturbance_profile_in_a_parameter_file(tmp_path, capsys):
    bad = tmp_path / 'scenario.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    scenario:\n      disturbance_profile:\n'
                   '        times: [10.0, 5.0]\n        values: [0.01, 0.0]\n')
    with pytest.raises(SystemExit) as info:
        simulate.main(['--params-file', str(bad), '--csv', str(tmp_path / 'x.csv')])
    assert info.value.code == 2
    assert 'strictly increasing' in capsys.readouterr().err


def test_simulator_follows_the_profile():
    params = load_tank_parameters()
    profile = DisturbanceProfile((4.0, 8.0), (0.01, -0.005))
    function = lambda t: 0.0 if t < 4.0 else (0.01 if t < 8.0 else -0.005)  # noqa: E731
    rk = IntegratorSettings(method='DOP853')
    a = TankSimulator(params, 0.4, disturbance=profile)  # CVODES between the profile's changes
    b = TankSimulator(params, 0.4, disturbance=function)  # a plain function: DOP853 throughout
    same_a, same_b = TankSimulator(params, 0.4, disturbance=profile, integrator=rk), TankSimulator(params, 0.4, disturbance=function, integrator=rk)
    q = 0.05
    for _ in range(6):
        assert a.step(q, 2.0) == pytest.approx(b.step(q, 2.0), abs=1e-10)
        assert same_a.step(q, 2.0) == same_b.step(q, 2.0)
    rest = TankSimulator(params, 0.4)
    rest.step(q, 12.0)
    assert a.h != rest.h


# -- the comparison ------------------------------------------------------------------------

def test_compare_offline_writes_json_markdown_and_figures(tmp_path, capsys):
    short = tmp_path / 'short.yaml'
    short.write_text('/**:\n  ros__parameters:\n    scenario:\n      duration: 60.0\n')
    out = tmp_path / 'out'
    scenarios, modes = ['mismatch', 'noise'], ['nmpc', 'lmpc']
    assert compare.main(['--offline', '--out', str(out), '--scenarios', *scenarios, '--modes', *modes,
                         '--params-file', str(short)]) == 0
    err = capsys.readouterr().err
    assert err.count('\r') >= 4 and '4/4' in err.split('\r')[-1]  # one line, rewritten after each run
    document = json.loads((out / 'compare.json').read_text())
    assert list(document) == scenarios
    keys = ['IAE_m_s', 'ISE_m2_s', 'undershoot_m', 'overshoot_m', 'violations', 'solve_median_ms']
    for scenario in scenarios:
        assert list(document[scenario]) == modes
        for mode in modes:
            row = document[scenario][mode]
            assert list(row) == keys
            assert isinstance(row['violations'], int) and row['violations'] == 0
            assert all(isinstance(row[k], float) and math.isfinite(row[k]) for k in keys if k != 'violations')
            assert row['solve_median_ms'] > 0.0
    # The numbers are those of simulate --scenario mismatch on the same configuration.
    config = compare.scenario_configuration('mismatch', None, [str(short)])
    result = run_closed_loop('lmpc', config.scenario, config.params, config.settings, config.tuning,
                             plant_params=config.plant_params)
    m = metrics_of(config, result)
    row = document['mismatch']['lmpc']
    assert (row['IAE_m_s'], row['ISE_m2_s'], row['undershoot_m'], row['overshoot_m']) == \
        (m.iae, m.ise, m.undershoot, m.overshoot)
    markdown = (out / 'compare.md').read_text()
    assert markdown.count('\n## ') == 2 and markdown.count('| metric | NMPC | LMPC |') == 2
    assert '## mismatch: paper reference, plant k_v -15 %, R2 -10 %' in markdown
    for scenario in scenarios:
        data = (out / f'{scenario}.png').read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 10000


@pytest.mark.parametrize('argv', [['--modes', 'pid'], ['--scenarios', 'moon'], ['--estimator', 'ukf'], []])
def test_compare_bad_arguments(tmp_path, argv, capsys):
    out = tmp_path / 'out'
    with pytest.raises(SystemExit) as info:
        compare.main(['--offline', *argv] + (['--out', str(out)] if argv else []))
    assert info.value.code == 2
    assert 'error' in capsys.readouterr().err
    assert not out.exists()


def test_estimator_method_from_the_command_line_else_the_estimator_files(tmp_path):
    mhe_file = tmp_path / 'mhe.yaml'
    mhe_file.write_text('/**:\n  ros__parameters:\n    estimator:\n      method: mhe\n      mhe:\n        window: 6\n')
    for argv, method in (([], 'ekf'), (['--params-file', str(mhe_file)], 'mhe'),
                         (['--params-file', str(mhe_file), '--estimator', 'ekf'], 'ekf'), (['--estimator', 'mhe'], 'mhe')):
        args = run.build_parser().parse_args(argv)
        config = load_configuration(args)
        assert config.estimator == method, argv
        estimator = run.run_parameters(args, config, None)['/**/estimator']['ros__parameters']
        assert estimator['estimator.method'] == method
        # in lockstep no wall-clock wait of the estimator runs out before the loop's own patience
        assert estimator.get('input_wait') == (run.LOCKSTEP_PATIENCE if args.clock == 'lockstep' else None)
    assert configuration('--params-file', str(mhe_file)).mhe.window == 6
