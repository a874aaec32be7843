"""Bad parameters: at run time (``set_parameters`` / ``set_parameters_atomically`` services of
the running plant, estimator and controller) every wrong type, out-of-range value,
inconsistent set and read-only parameter is rejected with a readable reason and leaves the
node unchanged; at start-up a bad parameter file makes the node exit non-zero at once,
naming the parameter on stderr.
"""
from __future__ import annotations

import math
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters, SetParameters, SetParametersAtomically
from std_msgs.msg import Float64
from trajectory_msgs.msg import JointTrajectory

from support.fakes import FakeEstimator
from support.limits import MPC, TANK, assert_flows_safe
from support.probe import Probe, parameter_msg
from support.processes import ros_environment, start_node, stop_all, wait_for
from tank_plant.ros.names import LATCHED_QOS

pytestmark = pytest.mark.ros

NODES = {"plant": "/tank/plant", "estimator": "/tank/estimator", "controller": "/tank/controller"}
# rcl_interfaces/msg/ParameterType: 1 bool, 2 integer, 3 double, 4 string, 8 double[], 9 string[]
WRONG_VALUES = {1: ["yes", 1], 2: [1.5, "ten"], 3: ["1.0", True], 4: [1.0, False], 8: [["a"], 1.0], 9: [1.0, [1.0]]}

#: (parameter, value, words the reason must contain), all rejected at run time.
OUT_OF_RANGE = {
    "controller": [
        ("mpc.horizon", 0, "out of range"), ("mpc.horizon", -3, "out of range"), ("mpc.horizon", 1001, "out of range"),
        ("mpc.weight_tracking", -1.0, "out of range"), ("mpc.weight_tracking", math.nan, "out of range"),
        ("mpc.weight_input_rate", math.inf, "out of range"),
        ("mpc.input_rate_min", 0.01, "input_rate_min <= 0"), ("mpc.input_rate_max", -0.01, "input_rate_min <= 0"),
        ("mpc.input_rate_max", math.nan, "finite"), ("mpc.input_rate_min", -math.inf, "finite"),
        ("mpc.level_max", TANK.h_max + 0.5, "tank.height"), ("mpc.level_min", -0.1, "out of range"),
        ("mpc.level_min", MPC.h_max, "level_min < mpc.level_max"),
        ("nmpc.max_iterations", 0, "out of range"), ("nmpc.tolerance", 0.0, "out of range"),
        ("lmpc.tolerance", 1.0, "out of range"), ("lmpc.max_iterations", -1, "out of range"),
        ("estimate_timeout", 0.0, "out of range"), ("estimate_wait", 61.0, "out of range"),
        ("mode", "pid", "one of"), ("mode", "", "one of"),
    ],
    "estimator": [
        ("stale_after", 0.0, "out of range"), ("stale_after", -1.0, "out of range"),
        ("input_wait", 11.0, "out of range"), ("input_wait", math.nan, "out of range"),
        ("estimator.measurement_noise", 0.0, "estimator.measurement_noise must be > 0"),
        ("estimator.process_noise_level", -1e-6, "out of range"),
        ("estimator.process_noise_disturbance", math.inf, "out of range"),
        ("measurement_margin", 1.5, "out of range"),
    ],
    "plant": [
        ("command_timeout", 0.0, "out of range"), ("command_timeout", -6.0, "out of range"),
        ("failsafe_flow", TANK.q_max + 0.4, "failsafe_flow must lie in"), ("failsafe_flow", -0.1, "out of range"),
        ("failsafe_flow", math.nan, "out of range"), ("disturbance", 5.0, "out of range"),
        ("disturbance_start", -1.0, "out of range"), ("lockstep.step_timeout", 0.0, "out of range"),
    ],
}

#: Sets that are each valid alone but not together (set atomically).
INCONSISTENT = {
    "controller": [
        {"mpc.level_min": 1.5, "mpc.level_max": 1.0},
        {"mpc.weight_tracking": 0.0, "mpc.weight_input_rate": 0.0},
        {"mpc.input_rate_min": 0.0, "mpc.input_rate_max": 0.0},
        {"mpc.level_max": 1.0, "mpc.level_min": 1.0},
    ],
}

#: Read-only parameters (the tank model and the sampling are built from them at start-up),
#: including the inconsistent ones: q_min > q_max, sample_time <= 0, h_L outside (0, h_max).
READ_ONLY = {
    "controller": [("sample_time", 0.0), ("sample_time", -TANK.T_s), ("sample_time", TANK.T_s / 2),
                   ("tank.inlet_flow_min", 2 * TANK.q_max), ("tank.inlet_flow_max", TANK.q_max / 2),
                   ("tank.linearisation_level", TANK.h_max + 0.5), ("tank.linearisation_level", 0.0),
                   ("tank.height", TANK.h_max / 2), ("nmpc.solver", "ipopt")],
    "estimator": [("sample_time", 0.0), ("tank.inlet_flow_min", 2 * TANK.q_max), ("tank.linearisation_level", -1.0),
                  ("estimator.initial_covariance_level", 1.0)],
    "plant": [("sample_time", -1.0), ("tank.inlet_flow_min", 2 * TANK.q_max), ("clock_mode", "lockstep"),
              ("initial_level", 1.0), ("noise_std", 0.1), ("stop_time", 10.0),
              ("disturbance_profile.times", [5.0]), ("disturbance_profile.values", [0.01]),
              ("command_sources", "any")],
}


class NodeRig:
    def __init__(self, name, env, logdir) -> None:
        self.name, self.fqn = name, NODES[name]
        params = {"sample_time": 0.2}
        if name == "controller":
            params.update(estimate_wait=0.08, estimate_timeout=0.8)
        self.process, self.probe = start_node(name, env, logdir, params), None
        try:
            self.probe = Probe(env)
            self.probe.call(ListParameters, f"{self.fqn}/list_parameters", ListParameters.Request(), timeout=60)
        except BaseException:
            self.close()
            raise

    def all_parameters(self) -> dict:
        names = list(self.probe.call(ListParameters, f"{self.fqn}/list_parameters", ListParameters.Request()).result.names)
        return self.probe.get_parameters(self.fqn, names)

    def types(self) -> dict[str, int]:
        names = list(self.probe.call(ListParameters, f"{self.fqn}/list_parameters", ListParameters.Request()).result.names)
        reply = self.probe.call(DescribeParameters, f"{self.fqn}/describe_parameters", DescribeParameters.Request(names=names))
        return {d.name: d.type for d in reply.descriptors}

    def expect_rejected(self, values: dict, words: str = "", atomically: bool = False) -> None:
        results = self.probe.set_parameters(self.fqn, values, atomically=atomically)
        for r in results:
            assert not r.successful, f"{self.name}: {values} was accepted"
            assert r.reason.strip(), f"{self.name}: {values} rejected without a reason"
            assert words.lower() in r.reason.lower(), f"{self.name}: {values}: reason {r.reason!r} lacks {words!r}"

    def close(self) -> None:
        try:
            if self.probe is not None:
                self.probe.close()
        finally:
            stop_all([self.process])


@pytest.fixture(scope="module")
def node_rig(tmp_path_factory):
    """The running node ``name``, one per name for the module's tests (a rejected parameter
    changes nothing, so each test sees the node as it was; the valid value each test sets at
    its end is then part of its "before")."""
    rigs: dict[str, NodeRig] = {}
    env, logdir = ros_environment(), tmp_path_factory.mktemp("parameters")

    def get(name):
        if name not in rigs:
            rigs[name] = NodeRig(name, env, logdir)
        return rigs[name]

    yield get
    for r in rigs.values():
        r.close()


def _check_unchanged_and_alive(rig: NodeRig, before: dict) -> None:
    after = rig.all_parameters()
    assert _same(after, before), {k: (before.get(k), after.get(k)) for k in after if not _same({k: after[k]}, {k: before.get(k)})}
    assert rig.process.alive(), rig.process.output()[-2000:]
    # and the service still works: a valid value is accepted
    valid = {"controller": ("mpc.weight_tracking", 2.0), "estimator": ("stale_after", 7.0),
             "plant": ("command_timeout", 7.0)}[rig.name]
    results = rig.probe.set_parameters(rig.fqn, {valid[0]: valid[1]})
    assert results[0].successful, results[0].reason


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] == b[k] or (isinstance(a[k], float) and math.isnan(a[k]) and math.isnan(b[k]))
                                        for k in a)


@pytest.mark.parametrize("name", list(NODES))
def test_every_parameter_with_a_wrong_type_rejected(node_rig, name):
    rig = node_rig(name)
    before = rig.all_parameters()
    types = rig.types()
    assert len(types) >= 8
    for parameter, kind in types.items():
        for wrong in WRONG_VALUES[kind]:
            results = rig.probe.set_parameters(rig.fqn, {parameter: wrong})
            assert not results[0].successful, f"{parameter} accepted {wrong!r}"
            assert results[0].reason.strip(), f"{parameter}: no reason"
        # undeclaring (a value of type NOT_SET) is refused too
        results = rig.probe.set_parameters(rig.fqn, {parameter: None})
        assert not results[0].successful, f"{parameter} could be undeclared"
    _check_unchanged_and_alive(rig, before)


@pytest.mark.parametrize("name", list(NODES))
def test_out_of_range_and_inconsistent_parameters_rejected(node_rig, name):
    rig = node_rig(name)
    before = rig.all_parameters()
    for parameter, value, words in OUT_OF_RANGE[name]:
        rig.expect_rejected({parameter: value}, words)
        rig.expect_rejected({parameter: value}, words, atomically=True)
    for values in INCONSISTENT.get(name, []):
        rig.expect_rejected(values, atomically=True)
    _check_unchanged_and_alive(rig, before)


@pytest.mark.parametrize("name", list(NODES))
def test_read_only_parameters_rejected(node_rig, name):
    rig = node_rig(name)
    before = rig.all_parameters()
    for parameter, value in READ_ONLY[name]:
        rig.expect_rejected({parameter: value}, "read-only")
    _check_unchanged_and_alive(rig, before)


def _parameter_requests(name: str) -> list:
    """(service type, service, request) of each parameter service of node ``name``, each
    request changing nothing: the sets are rejected, one by rclpy (its type), one by the node's
    own parameter callback (a value within the declared range that the node's checks refuse)."""
    parameter, value = next((p, v) for p, v, words in OUT_OF_RANGE[name] if words != "out of range")
    wrong_type = [parameter_msg("sample_time", "x")]
    return [
        (ListParameters, "list_parameters", ListParameters.Request()),
        (DescribeParameters, "describe_parameters", DescribeParameters.Request(names=["sample_time"])),
        (GetParameters, "get_parameters", GetParameters.Request(names=["sample_time"])),
        (SetParameters, "set_parameters", SetParameters.Request(parameters=wrong_type)),
        (SetParameters, "set_parameters", SetParameters.Request(parameters=[parameter_msg(parameter, value)])),
        (SetParametersAtomically, "set_parameters_atomically", SetParametersAtomically.Request(parameters=wrong_type)),
        (SetParametersAtomically, "set_parameters_atomically",
         SetParametersAtomically.Request(parameters=[parameter_msg(parameter, value)])),
    ]


@pytest.mark.parametrize("name", list(NODES))
def test_node_answers_new_clients_at_once_and_parsed_the_stack_profile(node_rig, name):
    """Each parameter service answers the one request of a client made just before it (the
    moment the service's response writer has to match the new client's reader: with Fast DDS's
    default 0.1 s wait it dropped the reply, "failed to send response"), with no retry, and
    Fast DDS read the stack's profile (fastdds_discovery.xml, with its 'service' writer)
    without an XML error. The test makes its own requests, so it holds alone and in any order."""
    rig = node_rig(name)
    node = rig.probe.node
    for _ in range(2):
        for srv_type, service, request in _parameter_requests(name):
            with rig.probe.lock:
                client = node.create_client(srv_type, f"{rig.fqn}/{service}")
            try:
                assert client.wait_for_service(timeout_sec=30), service
                future = client.call_async(request)
                wait_for(future.done, 10, f"the reply of {service} to a new client's only request")
                result = future.result()
                assert result is not None, service
                outcomes = {SetParameters: lambda: result.results, SetParametersAtomically: lambda: [result.result]}
                assert not any(r.successful for r in outcomes.get(srv_type, list)()), (service, result)
            finally:
                with rig.probe.lock:
                    node.destroy_client(client)
    output = rig.process.output()
    assert "failed to send response" not in output and "XMLPARSER" not in output, output[-3000:]


def test_running_controller_unchanged_by_rejected_parameters(ros_env, tmp_path):
    """The controller keeps solving with its horizon (N + 1 predicted levels) and its bounds
    while a stream of bad parameter sets is rejected."""
    controller = start_node("controller", ros_env, tmp_path, {"sample_time": 0.2, "estimate_wait": 0.08,
                                                               "estimate_timeout": 0.8})
    probe = Probe(ros_env)
    try:
        probe.subscribe("/diagnostics", DiagnosticArray)
        probe.subscribe("/tank/predicted_level", JointTrajectory)
        estimator = FakeEstimator(probe, 0.2)
        setpoint = probe.publisher("/tank/setpoint", Float64, LATCHED_QOS)
        wait_for(lambda: estimator.connected() and setpoint.get_subscription_count() > 0, 60, "the controller")
        setpoint.publish(Float64(data=1.0))
        estimator.start()
        wait_for(lambda: probe.count("/tank/predicted_level") >= 3, 20, "the controller's predictions")
        since = time.monotonic()
        for values in ({"mpc.horizon": 0}, {"mpc.horizon": 2.5}, {"mpc.level_max": TANK.h_max + 1.0},
                       {"sample_time": 0.0}, {"tank.inlet_flow_min": 5 * TANK.q_max}, {"mpc.input_rate_max": -1.0},
                       {"mode": "pid"}):
            assert not probe.set_parameters("/tank/controller", values)[0].successful, values
        wait_for(lambda: len(probe.messages("/tank/predicted_level", since)) >= 5, 20, "predictions after")
        assert {len(m.points) for m in probe.messages("/tank/predicted_level", since)} == {MPC.N + 1}
        samples = [s for s in probe.statuses("/tank/controller") if "t_s" in s and s["reference_source"] != "none"]
        assert samples and all(s["status"] == "optimal" and s["mode"] == "nmpc" for s in samples)
        estimator.stop()
        assert_flows_safe(estimator.commands, initial=estimator.initial_flow)
        assert controller.alive()
    finally:
        probe.close()
        stop_all([controller])


# -- start-up ------------------------------------------------------------------------------------

#: (node, parameter file body under ros__parameters, text stderr must name)
BAD_FILES = [
    ("controller", {"mpc": {"horizon": 0}}, "mpc.horizon"),
    ("controller", {"mpc": {"horizon": "ten"}}, "mpc.horizon"),
    ("controller", {"mpc": {"level_max": TANK.h_max + 0.5}}, "mpc.level_max"),
    ("controller", {"mode": "pid"}, "mode"),
    ("controller", {"lmpc": {"solver_options": "{sigmaa: 1.0}"}}, "lmpc.solver_options: OSQP has no option 'sigmaa'"),
    ("controller", {"tank": {"inlet_flow_min": 2 * TANK.q_max}}, "tank.inlet_flow_min"),
    ("controller", {"sample_time": 0.0}, "sample_time"),
    ("estimator", {"sample_time": -2.0}, "sample_time"),
    ("estimator", {"tank": {"linearisation_level": TANK.h_max + 0.5}}, "tank.linearisation_level"),
    ("estimator", {"stale_after": 0.0}, "stale_after"),
    ("estimator", {"estimator": {"measurement_noise": "big"}}, "estimator.measurement_noise"),
    ("plant", {"failsafe_flow": TANK.q_max + 0.4}, "failsafe_flow"),
    ("plant", {"command_timeout": -1.0}, "command_timeout"),
    ("plant", {"clock_mode": "fast"}, "clock_mode"),
    ("plant", {"command_sources": "all"}, "command_sources"),
    ("plant", {"initial_level": TANK.h_max + 1.0}, "initial_level"),
]


@pytest.mark.parametrize("node, body, named", BAD_FILES, ids=[f"{n}-{w}-{i}" for i, (n, _, w) in enumerate(BAD_FILES)])
def test_bad_parameter_file_fails_fast_naming_the_parameter(ros_env, tmp_path, node, body, named):
    import yaml

    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": body}}))
    process = start_node(node, ros_env, tmp_path, extra=["--params-file", str(path)])
    try:
        code = process.wait(30)
    finally:
        process.stop()
    err = process.output()
    assert code != 0, f"{node} started with {body}:\n{err[-1500:]}"
    assert named in err, f"stderr does not name {named!r}:\n{err[-1500:]}"
    assert "Traceback" not in err, f"a traceback instead of a readable error:\n{err[-3000:]}"


def test_malformed_parameter_file_fails_fast(ros_env, tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("/**:\n  ros__parameters:\n    mpc: {horizon: [1, 2\n")
    process = start_node("controller", ros_env, tmp_path, extra=["--params-file", str(path)])
    try:
        code = process.wait(30)
    finally:
        process.stop()
    err = process.output()
    assert code != 0, err[-1500:]
    assert "broken.yaml" in err or "parse" in err.lower(), err[-1500:]
