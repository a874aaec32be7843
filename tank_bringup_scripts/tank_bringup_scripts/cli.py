"""Command-line options shared by the scripts: parameter files, scenario and tuning overrides."""
from __future__ import annotations

import argparse
from dataclasses import dataclass

from tank_bringup_scripts.scenario import Scenario, load_scenario, scenario_files, scenario_names
from tank_estimator.estimators import ESTIMATOR_METHODS
from tank_estimator.filters import EstimatorTuning, load_estimator_tuning
from tank_estimator.mhe import MHESettings
from tank_mpc.reference import ReferenceProfile
from tank_mpc.settings import MPCSettings, load_mpc_settings
from tank_mpc.solver_options import nmpc_pass_through
from tank_plant.model import TankParameters, default_tank_file, load_tank_parameters
from tank_plant.params import ParameterFileError, package_config, read_parameter_file, read_parameter_files, require

#: The only parameters a plant parameter file may set: the tank's physics (not its sampling).
PLANT_PARAMETER_PREFIX = "tank."


@dataclass(frozen=True)
class Configuration:
    params: TankParameters
    settings: MPCSettings
    tuning: EstimatorTuning
    scenario: Scenario
    #: The plant's tank (the design model ``params`` unless a plant parameter file is given) and that file.
    plant_params: TankParameters
    plant_files: list[str]
    #: ``estimator.method`` (``--estimator``, else the estimator files') and the MHE's settings.
    estimator: str
    mhe: MHESettings


def add_configuration_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=scenario_names(), default="paper",
                        help="scenario of the library (config/scenarios/NAME.yaml of tank_bringup_scripts, "
                             "over config/scenario.yaml, the paper's)")
    parser.add_argument("--estimator", choices=ESTIMATOR_METHODS,
                        help="estimator of the nonlinear design model (default: estimator.method of the estimator's "
                             "parameter files, ekf)")
    parser.add_argument("--plant-params-file", metavar="YAML",
                        help="tank.* parameters of the plant only (plant-model mismatch): the controller and the "
                             "estimator keep the design model; overrides the scenario's plant")
    parser.add_argument("--params-file", action="append", default=[], metavar="YAML",
                        help="extra ROS parameter file(s) overriding the packages' defaults (tank, controller, "
                             "estimator and scenario parameters alike); may be repeated")
    g = parser.add_argument_group("scenario overrides")
    g.add_argument("--step-times", type=float, nargs="+", metavar="T", help="reference step times [s]")
    g.add_argument("--levels", type=float, nargs="+", metavar="H",
                   help="reference levels [m]: the initial one, then one after each step time")
    g.add_argument("--initial-level", type=float, help="h(0) [m] (steady state)")
    g.add_argument("--duration", type=float, help="[s]")
    g.add_argument("--disturbance", type=float, help="unmeasured inlet-flow disturbance [m^3/s]")
    g.add_argument("--disturbance-start", type=float, help="time the disturbance starts [s]")
    g.add_argument("--noise", type=float, help="measurement noise standard deviation [m]")
    g.add_argument("--seed", type=int, help="seed of the measurement noise")
    g = parser.add_argument_group("controller overrides")
    g.add_argument("--horizon", type=int, help="prediction horizon N [samples]")
    g.add_argument("--q-x", type=float, help="tracking weight Q_x")
    g.add_argument("--q-u", type=float, help="input-rate weight Q_u")


def parse_configuration(parser: argparse.ArgumentParser, argv: list[str] | None) -> tuple[argparse.Namespace, Configuration]:
    """Parse the command line and load the configuration; a bad value exits with its reason."""
    args = parser.parse_args(argv)
    try:
        return args, load_configuration(args)
    except ValueError as exc:
        parser.error(str(exc))


def configuration_files(extra: list[str], scenario: str = "paper") -> dict[str, list[str]]:
    """The parameter files of each part, in the order they apply: the package's, the
    library scenario's, then ``extra``."""
    return {
        "tank": [default_tank_file(), *extra],
        "controller": [str(package_config("tank_mpc", "controller.yaml")), *extra],
        "estimator": [str(package_config("tank_estimator", "estimator.yaml")), *extra],
        "scenario": [*scenario_files(scenario), *extra],
    }


def check_plant_parameter_file(path: str) -> None:
    """A plant parameter file sets tank.* parameters (of every node or of ``plant``) and nothing else."""
    others = sorted(k for k in read_parameter_file(path, "plant") if not k.startswith(PLANT_PARAMETER_PREFIX))
    if others:
        raise ParameterFileError(f"{path}: a plant parameter file may set only {PLANT_PARAMETER_PREFIX}* parameters, "
                                 f"got {', '.join(others)}")


def load_configuration(args: argparse.Namespace) -> Configuration:
    """Package defaults, then ``--params-file`` files, then the command-line overrides.
    Bad values raise ValueError naming the parameter."""
    files = configuration_files(args.params_file, args.scenario)
    params = load_tank_parameters(*files["tank"])
    settings = load_mpc_settings(*files["controller"]).replace(
        **{k: v for k, v in (("N", args.horizon), ("Q_x", args.q_x), ("Q_u", args.q_u)) if v is not None})
    settings.check_against(params)
    nmpc_pass_through(settings, getattr(args, "nmpc_solver", "sqp"))
    tuning = load_estimator_tuning(*files["estimator"])
    estimator_values, source = read_parameter_files(files["estimator"]), ", ".join(files["estimator"])
    estimator = args.estimator or require(estimator_values, "estimator.method", str, source)
    if estimator not in ESTIMATOR_METHODS:
        raise ValueError(f"{source}: estimator.method must be one of {', '.join(ESTIMATOR_METHODS)}, got {estimator!r}")
    mhe = MHESettings.from_mapping(estimator_values, source)
    scenario = load_scenario(*files["scenario"])
    reference = scenario.reference
    if args.step_times is not None or args.levels is not None:
        times = args.step_times if args.step_times is not None else reference.times[1:]
        levels = args.levels if args.levels is not None else reference.levels
        if len(levels) != len(times) + 1:
            raise ValueError(f"--levels needs one more value than --step-times ({len(times)} step times, "
                             f"{len(levels)} levels)")
        reference = ReferenceProfile([0.0, *times], levels)
    scenario = scenario.with_overrides(
        reference=reference, initial_level=args.initial_level, duration=args.duration,
        disturbance=args.disturbance, disturbance_start=args.disturbance_start,
        noise_std=args.noise, seed=args.seed,
    )
    if not 0.0 <= scenario.initial_level <= params.h_max:
        raise ValueError(f"initial level must lie in [0, {params.h_max}] m, got {scenario.initial_level}")
    plant_file = args.plant_params_file or scenario.plant_parameters_file()
    plant_files = [] if plant_file is None else [str(plant_file)]
    for path in plant_files:
        check_plant_parameter_file(path)
    plant_params = load_tank_parameters(*files["tank"], *plant_files) if plant_files else params
    if not 0.0 <= scenario.initial_level <= plant_params.h_max:
        raise ValueError(f"initial level must lie in [0, {plant_params.h_max}] m (the plant's tank.height), "
                         f"got {scenario.initial_level}")
    return Configuration(params, settings, tuning, scenario, plant_params, plant_files, estimator, mhe)
