"""The controller node and the solver-options pass-through at run time: an unknown option, or
one a setting owns, is rejected with the reason and changes nothing; valid ones are accepted.
(A parameter file with an unknown one stops the start: test_reliability_parameters.)"""
from __future__ import annotations

import pytest
from rcl_interfaces.srv import ListParameters

from support.probe import Probe
from support.processes import start_node, stop_all

pytestmark = pytest.mark.ros

FQN = "/tank/controller"


def test_solver_options_set_at_run_time(ros_env, tmp_path):
    process = start_node("controller", ros_env, tmp_path)
    probe = None
    try:
        probe = Probe(ros_env)
        probe.call(ListParameters, f"{FQN}/list_parameters", ListParameters.Request(), timeout=60)
        names = ["nmpc.solver_options", "lmpc.solver_options"]
        before = probe.get_parameters(FQN, names)
        assert before == {"nmpc.solver_options": "{}", "lmpc.solver_options": "{}"}
        for name, value, reason in [("nmpc.solver_options", "{max_itr: 5}", "has no option 'max_itr'"),
                                    ("nmpc.solver_options", "{max_iter: 5}", "set nmpc.max_iterations instead"),
                                    ("lmpc.solver_options", "{eps_abs: 1.0}", "set lmpc.tolerance instead"),
                                    ("lmpc.solver_options", "[1]", "must be a YAML mapping")]:
            result = probe.set_parameters(FQN, {name: value})[0]
            assert not result.successful and reason in result.reason, (value, result.reason)
        assert probe.get_parameters(FQN, names) == before
        good = {"nmpc.solver_options": "{max_iter_ls: 5}", "lmpc.solver_options": "{sigma: 1.0e-7}"}
        result = probe.set_parameters(FQN, good, atomically=True)[0]
        assert result.successful, result.reason
        assert probe.get_parameters(FQN, names) == good
        assert process.alive(), process.output()[-2000:]
    finally:
        if probe is not None:
            probe.close()
        stop_all([process])
