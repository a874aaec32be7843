"""Core: the solver-options pass-through (``nmpc.solver_options``, ``lmpc.solver_options``: a
YAML mapping in a string parameter). Options reach the solvers (OSQP's iteration count,
polishing; IPOPT's iterations); an unknown option, one a setting owns, a wrong type, a
mapping instead of a string are refused naming the parameter, and the supervisor's
controllers stay as they were; ``simulate --params-file`` exits with the reason."""
import subprocess
import sys

import pytest
import yaml

from tank_mpc.lmpc import LMPC
from tank_mpc.nmpc import NMPC
from tank_mpc.settings import MPCSettings, load_mpc_settings
from tank_mpc.supervisor import ControllerSupervisor
from tank_plant.model import load_tank_parameters
from tank_plant.params import read_parameter_files

PARAMS = load_tank_parameters()
SETTINGS = load_mpc_settings()
#: A cold transient: a nearly empty tank asked to fill.
PROBLEM = (0.3, 0.0, 0.0, 1.8)

#: (field, text, words of the error)
REFUSED = [
    ("nmpc_solver_options", "{max_itr: 5}", "nmpc.solver_options: CasADi's sqpmethod (nmpc.solver sqp) has no "
                                            "option 'max_itr'; did you mean max_iter"),
    ("nmpc_solver_options", "{max_iter: 5}", "set nmpc.max_iterations instead"),
    ("nmpc_solver_options", "{tol_pr: 1.0e-3}", "set nmpc.tolerance instead"),
    ("nmpc_solver_options", "{qpsol_options: {foo: 1}}", "qrqp has no option 'qpsol_options.foo'"),
    ("nmpc_solver_options", "{min_step_size: abc}", "Illegal type for min_step_size"),
    ("nmpc_solver_options", "[1, 2]", "nmpc.solver_options must be a YAML mapping"),
    ("nmpc_solver_options", "{a: [}", "nmpc.solver_options must be a YAML mapping"),
    ("lmpc_solver_options", "{sigmaa: 1}", "lmpc.solver_options: OSQP has no option 'sigmaa'; did you mean sigma?"),
    ("lmpc_solver_options", "{eps_abs: 1.0}", "set lmpc.tolerance instead"),
    ("lmpc_solver_options", "{sigma: abc}", "OSQP's sigma takes a float"),
    ("lmpc_solver_options", "{alpha: -3.0}", "lmpc.solver_options: OSQP refused them"),
]


def _build(field, text):
    settings = SETTINGS.replace(**{field: text})
    return NMPC(PARAMS, settings) if field.startswith("nmpc") else LMPC(PARAMS, settings)


def test_osqp_options_reach_the_solver():
    default = LMPC(PARAMS, SETTINGS).solve(*PROBLEM)
    unterminated = LMPC(PARAMS, SETTINGS.replace(lmpc_solver_options="{check_termination: 0}")).solve(*PROBLEM)
    unpolished = LMPC(PARAMS, SETTINGS.replace(lmpc_solver_options='{"polishing": false}')).solve(*PROBLEM)  # JSON
    assert default.success and unterminated.success and unpolished.success
    assert default.iterations < SETTINGS.lmpc_max_iter and unterminated.iterations == SETTINGS.lmpc_max_iter
    assert default.u == pytest.approx(PARAMS.q_min + SETTINGS.dq_max, abs=1e-12)  # polished: on the rate bound
    assert abs(unpolished.u - default.u) > 1e-9  # the ADMM iterate


def test_casadi_options_reach_the_solver():
    iterations = {}
    for text in ("{}", "{ipopt: {mu_strategy: monotone}}", "{ipopt.mu_strategy: monotone}"):
        solution = NMPC(PARAMS, SETTINGS.replace(nmpc_solver_options=text), solver="ipopt").solve(*PROBLEM)
        assert solution.success, solution.solver_status
        iterations[text] = solution.iterations
    assert iterations["{ipopt: {mu_strategy: monotone}}"] == iterations["{ipopt.mu_strategy: monotone}"]
    assert iterations["{ipopt: {mu_strategy: monotone}}"] != iterations["{}"], iterations
    sqp = NMPC(PARAMS, SETTINGS.replace(nmpc_solver_options="{max_iter_ls: 5, qpsol_options: {max_iter: 80}}"))
    assert sqp.solve(*PROBLEM).success


@pytest.mark.parametrize("field, text, words", REFUSED, ids=[text for _, text, _ in REFUSED])
def test_bad_options_refused_naming_the_parameter(field, text, words):
    with pytest.raises(ValueError) as error:
        _build(field, text)
    assert words in str(error.value)


@pytest.mark.parametrize("solver, text, words", [
    ("ipopt", "{ipopt: {foo: 1}}", "No such IPOPT option: foo"),
    ("ipopt", "{ipopt.max_iter: 5}", "set nmpc.max_iterations instead"),
    ("fatrop", "{fatrop: {foo: 1}}", "Fatrop option not supported: foo"),
    ("fatrop", "{nx: [1]}", "the structure of the NLP"),
])
def test_bad_plugin_options_refused(solver, text, words):
    with pytest.raises(ValueError, match="nmpc.solver_options") as error:
        NMPC(PARAMS, SETTINGS.replace(nmpc_solver_options=text), solver=solver)
    assert words in str(error.value)


def test_refused_options_leave_the_supervisor_as_it_was():
    supervisor = ControllerSupervisor(PARAMS, SETTINGS)
    controllers = dict(supervisor.controllers)
    for field, text, words in REFUSED:
        with pytest.raises(ValueError, match="solver_options"):
            supervisor.configure(SETTINGS.replace(**{field: text}) if field.startswith("nmpc") else
                                 MPCSettings.from_mapping({**SETTINGS.to_mapping(), "lmpc.solver_options": text}))
        assert supervisor.settings is SETTINGS and supervisor.controllers == controllers


def test_a_mapping_instead_of_a_string_is_refused(tmp_path):
    """ROS would drop nmpc.solver_options.max_iter_ls of a nested mapping without a word."""
    path = tmp_path / "nested.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"nmpc": {"solver_options": {"max_iter_ls": 5}}}}}))
    with pytest.raises(ValueError, match="write nmpc.solver_options as a YAML mapping in a string"):
        MPCSettings.from_mapping({**SETTINGS.to_mapping(), **read_parameter_files([path])})


def test_simulate_params_file(tmp_path):
    good, bad = tmp_path / "good.yaml", tmp_path / "bad.yaml"
    good.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"lmpc": {"solver_options": "{check_termination: 0}"}}}}))
    bad.write_text(yaml.safe_dump({"/**": {"ros__parameters": {"nmpc": {"solver_options": "{max_itr: 5}"}}}}))
    run = [sys.executable, "-m", "tank_bringup_scripts.simulate", "--duration", "20"]
    refused = subprocess.run([*run, "--params-file", str(bad)], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "has no option 'max_itr'" in refused.stderr, refused.stderr
    assert "Traceback" not in refused.stderr
    csv = tmp_path / "lmpc.csv"
    accepted = subprocess.run([*run, "--mode", "lmpc", "--params-file", str(good), "--csv", str(csv)],
                              capture_output=True, text=True, timeout=120)
    assert accepted.returncode == 0, accepted.stderr
    assert len(csv.read_text().splitlines()) == 1 + 10
