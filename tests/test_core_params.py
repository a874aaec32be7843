"""Core: ROS parameter files read without rclpy, and the validation of the values."""
import math
import textwrap

import pytest
import yaml

from tank_estimator.filters import load_estimator_tuning
from tank_mpc.settings import load_mpc_settings
from tank_plant.model import TankParameters, default_tank_file, load_tank_parameters
from tank_plant.params import ParameterFileError, package_config, read_parameter_file, read_parameter_files, require

TANK = {
    'valve_coefficient': '0.075',
    'height': '2.0',
    'radius_top': '1.0',
    'radius_bottom': '0.4',
    'inlet_flow_min': '0.0',
    'inlet_flow_max': '0.1',
    'linearisation_level': '0.4',
}


def tank_yaml(tmp_path, name='tank.yaml', sample_time='2.0', **changes):
    """A tank.yaml like the package's; a change of None drops the entry."""
    values = {**TANK, **changes}
    lines = ['/**:', '  ros__parameters:', '    tank:']
    lines += [f'      {key}: {value}' for key, value in values.items() if value is not None]
    if sample_time is not None:
        lines.append(f'    sample_time: {sample_time}')
    path = tmp_path / name
    path.write_text('\n'.join(lines) + '\n')
    return path


def test_default_file_and_written_file_agree(tmp_path):
    assert load_tank_parameters(tank_yaml(tmp_path)) == load_tank_parameters()
    assert load_tank_parameters(default_tank_file()) == load_tank_parameters()


@pytest.mark.parametrize('missing', sorted(TANK))
def test_missing_tank_parameter_named(tmp_path, missing):
    path = tank_yaml(tmp_path, **{missing: None})
    with pytest.raises(ParameterFileError, match=f"missing parameter 'tank.{missing}'"):
        load_tank_parameters(path)


def test_missing_sample_time_named(tmp_path):
    with pytest.raises(ParameterFileError, match="missing parameter 'sample_time'"):
        load_tank_parameters(tank_yaml(tmp_path, sample_time=None))


@pytest.mark.parametrize('value', ['two', '"2.0"', 'true', '[2.0]', 'null', '.nan'])
def test_mistyped_parameter_named(tmp_path, value):
    path = tank_yaml(tmp_path, height=value)
    with pytest.raises(ParameterFileError, match=r"tank\.height"):
        load_tank_parameters(path)
    if value != '.nan':
        with pytest.raises(ParameterFileError, match=r"parameter 'tank\.height' must be float"):
            load_tank_parameters(path)


def test_mapping_instead_of_number_named(tmp_path):
    # A mapping flattens to tank.height.a, so tank.height itself is missing.
    with pytest.raises(ParameterFileError, match=r"missing parameter 'tank\.height'"):
        load_tank_parameters(tank_yaml(tmp_path, height='{a: 1}'))


def test_message_names_the_file(tmp_path):
    path = tank_yaml(tmp_path, radius_top=None)
    with pytest.raises(ParameterFileError) as info:
        load_tank_parameters(path)
    assert str(path) in str(info.value)


def test_integer_accepted_for_float(tmp_path):
    assert load_tank_parameters(tank_yaml(tmp_path, height='2')).h_max == 2.0


def test_q_min_above_q_max_rejected(tmp_path):
    with pytest.raises(ValueError, match='inlet_flow_min'):
        load_tank_parameters(tank_yaml(tmp_path, inlet_flow_min='0.2'))
    p = load_tank_parameters()
    with pytest.raises(ValueError, match='inlet_flow_min must be < tank.inlet_flow_max'):
        p.replace(q_min=0.2)
    with pytest.raises(ValueError, match='inlet_flow_min must be < tank.inlet_flow_max'):
        p.replace(q_min=0.1)  # equal bounds leave no input at all
    with pytest.raises(ValueError, match='inlet_flow_min'):
        p.replace(q_min=-0.01)


@pytest.mark.parametrize('h_L', [0.0, 2.0, -0.1, 2.5])
def test_linearisation_level_outside_tank_rejected(tmp_path, h_L):
    with pytest.raises(ValueError, match='linearisation_level'):
        load_tank_parameters(tank_yaml(tmp_path, linearisation_level=str(h_L)))
    with pytest.raises(ValueError, match='linearisation_level'):
        load_tank_parameters().replace(h_L=h_L)


@pytest.mark.parametrize('field', ['k_v', 'h_max', 'R1', 'R2', 'T_s'])
def test_non_positive_geometry_rejected(field):
    with pytest.raises(ValueError, match='must be > 0'):
        load_tank_parameters().replace(**{field: 0.0})


def test_non_finite_rejected():
    with pytest.raises(ValueError, match='finite'):
        load_tank_parameters().replace(k_v=float('nan'))


def test_later_file_overrides_and_node_sections(tmp_path):
    base = tank_yaml(tmp_path)
    override = tmp_path / 'override.yaml'
    override.write_text(textwrap.dedent('''\
        /**:
          ros__parameters:
            tank:
              linearisation_level: 1.0
        plant:
          ros__parameters:
            sample_time: 1.0
        '''))
    p = load_tank_parameters(base, override)
    assert p.h_L == 1.0 and p.q_L == pytest.approx(0.075)
    assert p.T_s == 2.0  # the 'plant' section does not apply to the node-less core
    flat = read_parameter_files([base, override], node_name='/ns/plant')
    assert flat['sample_time'] == 1.0 and flat['tank.linearisation_level'] == 1.0


def test_malformed_files_rejected(tmp_path):
    no_section = tmp_path / 'a.yaml'
    no_section.write_text('/**:\n  tank:\n    height: 2.0\n')
    with pytest.raises(ParameterFileError, match='ros__parameters'):
        read_parameter_file(no_section)
    not_mapping = tmp_path / 'b.yaml'
    not_mapping.write_text('- 1\n- 2\n')
    with pytest.raises(ParameterFileError, match='mapping'):
        read_parameter_file(not_mapping)
    broken = tmp_path / 'c.yaml'
    broken.write_text('/**: {ros__parameters: [\n')
    with pytest.raises(ParameterFileError, match='cannot read'):
        read_parameter_file(broken)
    with pytest.raises(ParameterFileError, match='cannot read'):
        read_parameter_file(tmp_path / 'does_not_exist.yaml')


def test_require():
    values = {'a': 1, 'b': 2.5, 'c': True, 'd': 'x', 'e': 3}
    assert require(values, 'a') == 1.0 and isinstance(require(values, 'a'), float)
    assert require(values, 'b') == 2.5
    assert require(values, 'e', int) == 3
    with pytest.raises(ParameterFileError, match="missing parameter 'z'"):
        require(values, 'z')
    with pytest.raises(ParameterFileError, match="parameter 'c' must be float"):
        require(values, 'c')
    with pytest.raises(ParameterFileError, match="parameter 'b' must be int"):
        require(values, 'b', int)
    with pytest.raises(ParameterFileError, match="parameter 'c' must be int"):
        require(values, 'c', int)
    with pytest.raises(ParameterFileError, match="parameter 'd' must be float"):
        require(values, 'd')


def test_controller_and_estimator_files_name_bad_parameters(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('/**:\n  ros__parameters:\n    mpc:\n      horizon: 10.5\n')
    with pytest.raises(ParameterFileError, match="'mpc.horizon' must be int"):
        load_mpc_settings(package_config('tank_mpc', 'controller.yaml'), bad)
    bad.write_text('/**:\n  ros__parameters:\n    estimator:\n      measurement_noise: 0.0\n')
    with pytest.raises(ParameterFileError, match='estimator.measurement_noise must be > 0'):
        load_estimator_tuning(package_config('tank_estimator', 'estimator.yaml'), bad)


#: Every value of controller.yaml and estimator.yaml the core reads: (file, parameter, attribute of
#: the settings it lands in, the retune's value where the file's is 0).
FILE_VALUES = [
    ('controller', 'mpc.horizon', 'N', 0), ('controller', 'mpc.weight_tracking', 'Q_x', 2.5),
    ('controller', 'mpc.weight_input_rate', 'Q_u', 40.0), ('controller', 'mpc.input_rate_min', 'dq_min', -0.02),
    ('controller', 'mpc.input_rate_max', 'dq_max', 0.005), ('controller', 'mpc.level_min', 'h_min', 0.1),
    ('controller', 'mpc.level_max', 'h_max', 1.8), ('controller', 'mpc.level_slack_weight_linear', 'rho_1', 500.0),
    ('controller', 'mpc.level_slack_weight_quadratic', 'rho_2', 50.0),
    ('controller', 'nmpc.max_iterations', 'nmpc_max_iter', 0), ('controller', 'nmpc.tolerance', 'nmpc_tol', 1e-9),
    ('controller', 'nmpc.time_budget', 'nmpc_time_budget', 0.5),
    ('controller', 'lmpc.max_iterations', 'lmpc_max_iter', 0), ('controller', 'lmpc.tolerance', 'lmpc_tol', 1e-5),
    ('estimator', 'estimator.process_noise_level', 'q_h', 4e-6),
    ('estimator', 'estimator.process_noise_disturbance', 'q_d', 3e-4),
    ('estimator', 'estimator.measurement_noise', 'R', 2.5e-5),
    ('estimator', 'estimator.initial_covariance_level', 'p0_h', 1e-3),
    ('estimator', 'estimator.initial_covariance_disturbance', 'p0_d', 2e-3),
    ('estimator', 'estimator.initial_disturbance', 'd0', 0.004),
]


def retuned_value(value, if_zero):
    """A valid value other than ``value``: an integer 3 more, a real half of it (``if_zero`` for 0)."""
    if isinstance(value, int):
        return value + 3
    return 0.5 * value if value != 0.0 else if_zero


LOADERS = {'controller': (load_mpc_settings, 'tank_mpc', 'controller.yaml'),
           'estimator': (load_estimator_tuning, 'tank_estimator', 'estimator.yaml')}


def package_file_value(which, parameter):
    """The value of ``parameter`` in the package's file, read with plain YAML."""
    _, package, name = LOADERS[which]
    node = yaml.safe_load(package_config(package, name).read_text())['/**']['ros__parameters']
    for part in parameter.split('.'):
        node = node[part]
    return node


@pytest.mark.parametrize('which, parameter, attribute, if_zero', FILE_VALUES, ids=[v[1] for v in FILE_VALUES])
def test_each_file_value_reaches_the_settings(tmp_path, which, parameter, attribute, if_zero):
    """The loaded settings hold the package file's value (whatever it is tuned to), and a later
    file that retunes it wins, the other values kept."""
    load = LOADERS[which][0]
    default = load()
    assert getattr(default, attribute) == package_file_value(which, parameter)
    retuned = retuned_value(getattr(default, attribute), if_zero)
    *sections, leaf = parameter.split('.')
    body = {leaf: retuned}
    for section in reversed(sections):
        body = {section: body}
    override = tmp_path / 'retune.yaml'
    override.write_text(yaml.safe_dump({'/**': {'ros__parameters': body}}))
    _, package, name = LOADERS[which]
    changed = load(package_config(package, name), override)
    assert getattr(changed, attribute) == retuned
    assert changed.replace(**{attribute: getattr(default, attribute)}) == default


def test_package_values_are_consistent():
    """What the package's tuning must satisfy, whatever its numbers: a horizon, weights that are
    not both zero, rate bounds around 0, level bounds inside the tank, a time budget within a
    sample, positive finite covariances."""
    params, s, t = load_tank_parameters(), load_mpc_settings(), load_estimator_tuning()
    s.check_against(params)
    assert isinstance(s.N, int) and s.N >= 1
    assert s.Q_x >= 0.0 and s.Q_u >= 0.0 and s.Q_x + s.Q_u > 0.0 and s.rho_1 >= 0.0 and s.rho_2 >= 0.0
    assert s.dq_min < 0.0 < s.dq_max
    assert 0.0 <= s.h_min < s.h_max <= params.h_max
    assert 0.0 <= s.nmpc_time_budget <= params.T_s and 0.0 < s.nmpc_tol < 1.0 and 0.0 < s.lmpc_tol < 1.0
    assert s.nmpc_max_iter >= 1 and s.lmpc_max_iter >= 1
    values = (t.q_h, t.q_d, t.R, t.p0_h, t.p0_d)
    assert all(math.isfinite(v) and v >= 0.0 for v in values) and t.R > 0.0 and math.isfinite(t.d0)
    assert abs(t.d0) <= params.q_max


def test_tank_parameters_round_trip():
    p = load_tank_parameters()
    assert TankParameters.from_mapping(p.to_mapping()) == p
