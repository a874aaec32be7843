"""The tank's constants as the packages define them, and the checks on published inlet flows.

Every number a test needs of the tank, the controller's rate limits or the plant's valve
comes from the packages' YAML files (``tank.yaml``, ``controller.yaml``, ``plant.yaml``),
never from a literal: a change of a default changes what the tests expect with it.
"""
from __future__ import annotations

import math

from tank_mpc.settings import load_mpc_settings
from tank_plant.model import load_tank_parameters, steady_state_flow
from tank_plant.params import package_config, read_parameter_files
from tank_plant.process import load_valve_settings

#: tank.yaml: k_v [m^2.5/s], h_max [m], q_min, q_max [m^3/s], h_L [m], T_s [s], ...
TANK = load_tank_parameters()
#: controller.yaml: horizon N, rate bounds dq_min, dq_max [m^3/s per sample], level bounds, ...
MPC = load_mpc_settings()
#: plant.yaml: command_timeout [s], failsafe_flow [m^3/s], initial_flow.
VALVE = load_valve_settings()
#: The nodes' own parameter files, by ROS parameter name (e.g. PLANT_DEFAULTS["initial_level"]).
PLANT_DEFAULTS = read_parameter_files([package_config("tank_plant", "plant.yaml")])
CONTROLLER_DEFAULTS = read_parameter_files([package_config("tank_mpc", "controller.yaml")])
ESTIMATOR_DEFAULTS = read_parameter_files([package_config("tank_estimator", "estimator.yaml")])

Q_MIN, Q_MAX, H_MAX, T_S = TANK.q_min, TANK.q_max, TANK.h_max, TANK.T_s
#: The rate limit of the inlet flow [m^3/s per sample] (controller.yaml; symmetric there).
DQ_MAX = MPC.dq_max
#: Slack of the bound checks on published inlet flows [m^3/s] (the controllers clip exactly).
TOL = 1e-9
#: /diagnostics levels (diagnostic_msgs/DiagnosticStatus).
OK, WARN, ERROR = 0, 1, 2


def steady_flow(h: float) -> float:
    """k_v*sqrt(h) [m^3/s]: the inlet flow that holds ``h`` [m] without a disturbance."""
    return float(steady_state_flow(h, TANK))


def flow_violations(flows: list[float], initial: float | None = None) -> list[str]:
    """What is wrong with a sequence of published inlet flows: non-finite values, values
    outside [q_min, q_max], steps outside [dq_min, dq_max] (from ``initial`` for the first)."""
    problems = []
    previous = initial
    for k, u in enumerate(flows):
        if not math.isfinite(u):
            problems.append(f"#{k}: non-finite {u!r}")
            previous = None
            continue
        if not Q_MIN - TOL <= u <= Q_MAX + TOL:
            problems.append(f"#{k}: {u} outside [{Q_MIN}, {Q_MAX}]")
        if previous is not None and not MPC.dq_min - TOL <= u - previous <= MPC.dq_max + TOL:
            problems.append(f"#{k}: step {u - previous:+.6f} from {previous} outside the rate limits "
                            f"[{MPC.dq_min}, {MPC.dq_max}]")
        previous = u
    return problems


def assert_flows_safe(flows: list[float], initial: float | None = None, what: str = "inlet_flow") -> None:
    problems = flow_violations(flows, initial)
    assert not problems, f"{what}: {len(problems)} violations, first: {problems[:5]}"

#: The paper's two controllers: the tests that reproduce the paper run these; the
#: laboratory's tests run every mode of tank_plant.modes.MODES.
PAPER_MODES = ("nmpc", "lmpc")
