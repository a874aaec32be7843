"""Each settings class has one table (tank_plant.table): the packages' YAML files hold
exactly the parameters the nodes declare from those tables, every value within its range,
and the descriptors the nodes publish come from the same table."""
import pytest

from tank_estimator.estimator_node import ESTIMATOR_SPECS
from tank_estimator.filters import EstimatorTuning
from tank_mpc.controller_node import CONTROLLER_SPECS
from tank_plant.model import TankParameters
from tank_plant.params import package_config, read_parameter_files
from tank_plant.plant_node import PLANT_SPECS
from tank_plant.ros.parameters import descriptor
from tank_plant.table import Setting

#: package, config file, the settings its node declares from it
FILES = [
    ("tank_plant", "tank.yaml", list(TankParameters.table().values())),
    ("tank_plant", "plant.yaml", PLANT_SPECS),
    ("tank_estimator", "estimator.yaml", ESTIMATOR_SPECS),
    ("tank_mpc", "controller.yaml", CONTROLLER_SPECS),
]


@pytest.mark.parametrize("package, filename, specs", FILES, ids=[f[1] for f in FILES])
def test_yaml_holds_exactly_the_declared_parameters_within_range(package, filename, specs):
    values = read_parameter_files([package_config(package, filename)])
    assert set(values) == {s.name for s in specs}
    for spec in specs:
        if isinstance(values[spec.name], (int, float, str)) and not isinstance(values[spec.name], bool):
            value = values[spec.name]
            if spec.kind in (int, float) and isinstance(value, str):
                pytest.fail(f"{spec.name}: a string where a number is expected")
            if isinstance(value, str) or spec.kind in (int, float):
                assert spec.problem(value) is None, spec.problem(value)


def test_every_spec_has_a_description_and_a_unique_name():
    for _, _, specs in FILES:
        names = [s.name for s in specs]
        assert len(names) == len(set(names))
        assert all(isinstance(s, Setting) and s.description for s in specs)


def test_descriptor_comes_from_the_table():
    spec = TankParameters.table()["k_v"]
    d = descriptor(spec, 0.075)
    assert d.description == "valve coefficient k_v, q_out = k_v*sqrt(h) [m^2.5/s]" and d.read_only
    assert d.floating_point_range[0].from_value == 0.0
    spec = EstimatorTuning.table()["d0"]
    d = descriptor(spec, 0.0)
    assert (d.floating_point_range[0].from_value, d.floating_point_range[0].to_value) == (-1.0, 1.0)


@pytest.mark.parametrize("cls, attr, value, message", [
    (TankParameters, "k_v", 0.0, "tank.valve_coefficient must be > 0.0, got 0.0"),
    (TankParameters, "q_min", -0.1, "tank.inlet_flow_min must be >= 0.0, got -0.1"),
    (TankParameters, "T_s", float("nan"), "sample_time must be a finite number"),
    (EstimatorTuning, "R", 0.0, "estimator.measurement_noise must be > 0.0, got 0.0"),
    (EstimatorTuning, "d0", 2.0, "estimator.initial_disturbance must be <= 1.0, got 2.0"),
])
def test_validation_comes_from_the_table(cls, attr, value, message):
    good = {TankParameters: TankParameters.from_mapping(read_parameter_files([package_config("tank_plant", "tank.yaml")])),
            EstimatorTuning: EstimatorTuning.from_mapping(
                read_parameter_files([package_config("tank_estimator", "estimator.yaml")]))}[cls]
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        good.replace(**{attr: value})
