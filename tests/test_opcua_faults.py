"""Faults of the OPC UA bridge against the real PLC stand-in: real asyncua server and bridge
processes, real DDS, the test's own OPC UA client to fault the stand-in and look at it."""
import asyncio
import os
import time

import pytest
from asyncua import Client, ua
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64

from support.netns import Hosts, cannot_make_netns, ip
from support.opcua import PASSWORD, OpcUaRig
from support.probe import Probe
from support.processes import start_node, stop_all, wait_for
from tank_plant.opcua_tags import STAND_IN_TAGS

pytestmark = [pytest.mark.ros, pytest.mark.realtime]

BRIDGE = "/tank/plant"
#: The bridge's sample time in the tests without a controller [s].
FAST = {"sample_time": 0.5, "request_timeout": 0.3}
ERROR, WARN, OK = 2, 1, 0


#: The PLC's host of the network-cut test (a network namespace): its subnet, this side's
#: address and the PLC's.
PLC_SUBNET = "10.217.{}.{}"
HERE, PLC = 1, 2


def _with_probe(rig, ros_env, processes):
    rig.processes = processes
    probe = Probe(ros_env)
    for topic in ("/tank/level", "/tank/applied_inlet_flow"):
        probe.subscribe(topic, Float64)
    probe.subscribe("/diagnostics", DiagnosticArray)
    rig.probe = probe
    return rig


@pytest.fixture
def rig(tmp_path, ros_env, stop_at_teardown):
    rig = _with_probe(OpcUaRig(tmp_path, ros_env), ros_env, stop_at_teardown)
    yield rig
    rig.probe.close()


@pytest.fixture
def remote_rig(tmp_path, ros_env, stop_at_teardown):
    """The rig with the stand-in on another host (a network namespace on a veth link); ``rig.cut(on)``
    takes the PLC's end of the link down (a pulled cable: no reset, no error, packets lost) or up."""
    x = os.getpid() % 200 + 20
    namespace, veth = f"tankplc{os.getpid() % 10000}", f"vp{os.getpid() % 100000}"
    with Hosts() as hosts:
        hosts.host(namespace, veth, PLC_SUBNET.format(x, PLC), here=PLC_SUBNET.format(x, HERE))
        rig = _with_probe(OpcUaRig(tmp_path, ros_env, address=PLC_SUBNET.format(x, PLC),
                                   server_prefix=hosts.exec_prefix(namespace)), ros_env, stop_at_teardown)
        rig.cut = lambda on: ip("-n", namespace, "link", "set", veth + "b", "down" if on else "up")
        try:
            yield rig
        finally:
            rig.probe.close()
            stop_all(stop_at_teardown)  # before the namespace goes


def _start(rig, what, *args, **kwargs):
    process = getattr(rig, f"start_{what}")(*args, **kwargs)
    rig.processes.append(process)
    return process


def _statuses(rig, since=0.0):
    return rig.probe.statuses(BRIDGE, since)


def _count(status, key):
    return int(status[key])


def test_server_down_at_start_retries_with_backoff_reports_error_and_publishes_nothing(rig):
    _start(rig, "bridge", **FAST, **{"reconnect.initial_delay": 0.25, "reconnect.max_delay": 2.0})
    wait_for(lambda: len(_statuses(rig)) >= 9, 30, "9 samples' statuses of the bridge")
    statuses = _statuses(rig)
    assert all(s["level"] == ERROR and "cannot connect" in s["message"] and "Connect" in s["message"]
               for s in statuses), [s["message"] for s in statuses]
    # back-off 0.25, 0.5, 1, 2, 2 s: about 6 attempts in the 4.5 s of these samples (a fixed 0.25 s: 18)
    attempts = _count(statuses[-1], "connection_attempts")
    span = statuses[-1]["wall"] - statuses[0]["wall"]
    assert 3 <= attempts <= 2 + span / 1.0, (attempts, span)
    assert rig.probe.count("/tank/level") == 0 and rig.probe.count("/tank/applied_inlet_flow") == 0
    t_up = time.monotonic()
    _start(rig, "server")
    wait_for(lambda: rig.probe.count("/tank/level") >= 2, 20, "levels once the PLC is up")
    ok = [s for s in _statuses(rig, t_up) if s["level"] == OK]
    assert ok and ok[-1]["connected"] == "True" and _count(ok[-1], "connections") == 1
    assert 0.0 < rig.probe.messages("/tank/level")[0].data < 2.0


@pytest.mark.parametrize("fault, reason", [("BadSensorFailure", "bad_status"), ("nan", "not_finite"),
                                           ("out_of_range", "out_of_range"), ("frozen", "stale")])
def test_a_bad_level_tag_is_not_published_and_counted(rig, fault, reason):
    _start(rig, "server")
    _start(rig, "bridge", **FAST, max_age=0.4)
    wait_for(lambda: rig.probe.count("/tank/level") >= 2, 30, "levels")
    rig.write("level_fault", fault, ua.VariantType.String)
    wait_for(lambda: any(_count(s, f"rejected_{reason}") >= 1 for s in _statuses(rig)), 10, f"a {reason} sample")
    first = next(s for s in _statuses(rig) if _count(s, f"rejected_{reason}") >= 1)
    wait_for(lambda: _count(_statuses(rig)[-1], f"rejected_{reason}") >= 4, 10, f"4 {reason} samples")
    last = _statuses(rig)[-1]
    assert rig.probe.received("/tank/level", first["wall"]) == [], "a bad level was published"
    assert rig.probe.received("/tank/applied_inlet_flow", first["wall"]) == [], "a flow without its level"
    assert first["level"] == WARN and reason in first["message"]
    others = [k for k in ("rejected_bad_status", "rejected_not_finite", "rejected_out_of_range", "rejected_stale")
              if k != f"rejected_{reason}"]
    assert all(_count(last, k) == 0 for k in others), {k: last[k] for k in others}
    rig.write("level_fault", "", ua.VariantType.String)
    t_clear = time.monotonic()
    wait_for(lambda: len(rig.probe.received("/tank/level", t_clear)) >= 2, 10, "levels again")
    assert all(0.0 <= m.msg.data <= 2.0 for m in rig.probe.received("/tank/level", t_clear))


def _setpoint_writable(rig):
    async def work(client, node):
        level = await client.get_node(node("flow_setpoint")).read_attribute(ua.AttributeIds.UserAccessLevel)
        return bool(level.Value.Value & ua.AccessLevel.CurrentWrite.mask)
    return rig.client(work)


def test_a_write_the_plc_refuses_is_counted_and_the_valve_keeps_its_flow(rig):
    _start(rig, "server")
    _start(rig, "bridge", **FAST)
    wait_for(lambda: rig.probe.count("/tank/level") >= 1, 30, "levels")
    command = rig.probe.publisher("/tank/inlet_flow", Float64)
    wait_for(lambda: command.get_subscription_count() >= 1, 10, "the bridge to subscribe")
    rig.write("local_mode", True, ua.VariantType.Boolean)
    wait_for(lambda: not _setpoint_writable(rig), 5, "the stand-in to make its setpoint read-only")
    t0 = time.monotonic()
    wait_for(lambda: (command.publish(Float64(data=0.07)) or True) and any(
        _count(s, "writes_refused") >= 1 for s in _statuses(rig, t0)), 10, "a refused write", poll=0.3)
    refused = next(s for s in _statuses(rig, t0) if "refused" in s["message"])
    assert refused["level"] == WARN and "BadUserAccessDenied" in refused["message"], refused["message"]
    assert rig.read("applied_flow") != pytest.approx(0.07)
    assert all(m.msg.data != pytest.approx(0.07) for m in rig.probe.received("/tank/applied_inlet_flow", t0))
    rig.write("local_mode", False, ua.VariantType.Boolean)
    wait_for(lambda: _setpoint_writable(rig), 5, "the stand-in to make its setpoint writable")
    t1 = time.monotonic()
    wait_for(lambda: (command.publish(Float64(data=0.07)) or True) and any(
        m.msg.data == pytest.approx(0.07) for m in rig.probe.received("/tank/applied_inlet_flow", t1)),
        10, "the flow applied once remote again", poll=0.3)
    assert rig.read("applied_flow") == pytest.approx(0.07)


def test_bridge_killed_the_plc_watchdog_engages_within_command_timeout(rig):
    timeout = 1.5
    _start(rig, "server", plant={"command_timeout": timeout, "failsafe_flow": 0.0})
    bridge = _start(rig, "bridge", **FAST)
    wait_for(lambda: rig.probe.count("/tank/level") >= 1, 30, "levels")
    command = rig.probe.publisher("/tank/inlet_flow", Float64)
    wait_for(lambda: command.get_subscription_count() >= 1, 10, "the bridge to subscribe")

    async def watch(client, node):
        """Command every 0.25 s, kill the bridge, then poll the PLC until its fail-safe."""
        failsafe, flow = client.get_node(node("failsafe")), client.get_node(node("applied_flow"))
        for _ in range(12):
            command.publish(Float64(data=0.07))
            await asyncio.sleep(0.25)
        assert await flow.read_value() == pytest.approx(0.07) and not await failsafe.read_value()
        t_last = time.monotonic()
        bridge.kill9()
        t_kill = time.monotonic()
        while not await failsafe.read_value():
            assert time.monotonic() - t_kill < timeout + 2.0, "no fail-safe"
            await asyncio.sleep(0.02)
        return t_last, t_kill, time.monotonic(), await flow.read_value()

    t_last, t_kill, t_failsafe, flow = rig.client(watch)
    # the last write left the bridge before t_last; the stand-in scans every 0.05 s
    assert t_failsafe - t_kill <= timeout + 0.15, t_failsafe - t_kill
    assert t_failsafe - t_last >= timeout - 0.3, t_failsafe - t_last
    assert flow == 0.0


def _raw_session_without_certificate(endpoint):
    """A session on a channel without security, as a client without a certificate opens it
    (asyncua's Client refuses to try: the stand-in offers no such endpoint)."""
    async def run():
        client = Client(endpoint, timeout=3.0)
        await client.connect_socket()
        try:
            await client.send_hello()
            await client.open_secure_channel()
            params = ua.CreateSessionParameters(ClientNonce=b"0" * 32, EndpointUrl=endpoint, SessionName="nocert",
                                                RequestedSessionTimeout=60000, MaxResponseMessageSize=0,
                                                ClientDescription=ua.ApplicationDescription())
            await client.uaclient.create_session(params)
            token = ua.UserNameIdentityToken(UserName="tank", Password=PASSWORD.encode(), PolicyId="username")
            activated = None
            try:
                await client.uaclient.activate_session(ua.ActivateSessionParameters(UserIdentityToken=token))
                activated = "activated"
            except ua.UaStatusCodeError as exc:
                activated = type(exc).__name__
            try:
                value = await client.get_node(ua.NodeId(STAND_IN_TAGS["level"], 2)).read_value()
                read = f"read {value}"
            except ua.UaStatusCodeError as exc:
                read = type(exc).__name__
            return activated, read
        finally:
            client.disconnect_socket()

    return asyncio.run(run())


def test_clients_without_certificate_untrusted_or_with_a_wrong_password_are_refused(rig):
    _start(rig, "server")
    assert rig.client(lambda c, node: c.get_node(node("level")).read_value()) == pytest.approx(0.4)  # the good one
    assert _raw_session_without_certificate(rig.endpoint) == ("BadUserAccessDenied", "BadSessionNotActivated")
    with pytest.raises(ua.UaStatusCodeError, match="BadCertificateUntrusted|not trusted"):
        rig.client(lambda c, node: c.get_node(node("level")).read_value(), certificate=rig.stranger)
    with pytest.raises(ua.UaStatusCodeError, match="BadUserAccessDenied|permission"):
        rig.client(lambda c, node: c.get_node(node("level")).read_value(), password="wrong")
    # the bridge with an untrusted certificate: refused, ERROR, nothing published
    _start(rig, "bridge", **FAST, **{"security.certificate": str(rig.stranger.certificate),
                                     "security.private_key": str(rig.stranger.private_key)})
    wait_for(lambda: len(_statuses(rig)) >= 4, 30, "the bridge's statuses")
    assert all(s["level"] == ERROR and "BadCertificateUntrusted" in s["message"] for s in _statuses(rig)[1:]), \
        [s["message"] for s in _statuses(rig)]
    assert rig.probe.count("/tank/level") == 0


def test_a_server_whose_certificate_the_bridge_does_not_trust_is_refused(rig):
    _start(rig, "server")
    _start(rig, "bridge", **FAST, **{"security.server_certificate": str(rig.impostor.certificate)})
    wait_for(lambda: len(_statuses(rig)) >= 4, 30, "the bridge's statuses")
    statuses = _statuses(rig)
    assert all(s["level"] == ERROR and "is not the trusted" in s["message"] for s in statuses), \
        [s["message"] for s in statuses]
    assert rig.probe.count("/tank/level") == 0


@pytest.mark.window  # a 10 s outage and 2 s samples: wall time it cannot shorten
@pytest.mark.skipif(bool(cannot_make_netns()), reason=cannot_make_netns() or "ok")
def test_connection_lost_mid_run_and_back_no_stale_level_loop_back_within_two_samples(remote_rig):
    """The loop (estimator, controller, bridge; the stand-in on another host) on wall time at
    T_s = 2 s, at rest at 0.4 m; the network is cut at the PLC's end of the link (no TCP reset,
    packets lost) for OUTAGE s, past the estimator's stale_after and the PLC's own
    command_timeout (6 s: its valve closes), then restored."""
    rig = remote_rig
    T_s, rate, outage = 2.0, 0.01, 10.0
    rig.probe.subscribe("/tank/inlet_flow", Float64)
    server = _start(rig, "server")
    for name, params in (("reference_publisher", {"scenario.reference_times": [0.0], "scenario.reference_levels": [0.4]}),
                         ("estimator", {}), ("controller", {})):
        rig.processes.append(start_node(name, rig.env, rig.dir, params))
    _start(rig, "bridge", **{"reconnect.max_delay": 1.0})
    controller = lambda since=0.0: [s for s in rig.probe.statuses("/tank/controller", since) if "t_s" in s]  # noqa: E731
    wait_for(lambda: sum(s["message"] == "optimal" for s in controller()) >= 4, 90, "the loop to run")
    assert server.alive()
    t_stop = time.monotonic()
    rig.cut(True)
    try:
        wait_for(lambda: any(s["message"] == "safe input: estimate stale" for s in controller(t_stop)), 20,
                 "the controller's stale-estimate path")
        wait_for(lambda: any(s["level"] == ERROR for s in _statuses(rig, t_stop)), 5, "the bridge's ERROR")
        wait_for(lambda: time.monotonic() - t_stop >= outage, 2 * outage, "the end of the outage")
    finally:
        rig.cut(False)
    t_cont = time.monotonic()
    wait_for(lambda: len(rig.probe.received("/tank/level", t_cont)) >= 4, 30, "levels after the reconnection")
    wait_for(lambda: sum(s["message"] == "optimal" for s in controller(t_cont)) >= 2, 20, "the loop back")

    during = rig.probe.received("/tank/level", t_stop + 1.0)
    during = [m for m in during if m.wall < t_cont]
    assert during == [], f"{len(during)} levels published while the PLC did not answer"
    outage = [s for s in _statuses(rig, t_stop + 1.0) if s["wall"] < t_cont]
    assert outage and all(s["level"] == ERROR and ("connection lost" in s["message"] or "cannot connect" in s["message"])
                          for s in outage), [s["message"] for s in outage]
    after = rig.probe.received("/tank/level", t_cont)
    t_first = after[0].wall
    normal = next(s for s in controller(t_cont) if s["message"] == "optimal")
    assert normal["wall"] - t_first <= 2 * T_s + 0.5, (normal["wall"] - t_first)
    # the first commands after the reconnection: within the rate limit of the applied flow and of
    # each other. The applied flow is the PLC's fail-safe 0 (its watchdog fired during the cut) or
    # the last command before the cut (a write of the old connection, retransmitted by TCP once the
    # link is back, reached the PLC before its first read: either order can happen)
    applied = [m.msg.data for m in rig.probe.received("/tank/applied_inlet_flow", t_cont)]
    flows = [m.msg.data for m in rig.probe.received("/tank/inlet_flow", t_first)]
    commanded = [m.msg.data for m in rig.probe.received("/tank/inlet_flow") if m.wall < t_stop]
    assert applied[0] in (0.0, commanded[-1]), (applied[:3], commanded[-3:])
    steps = [abs(b - a) for a, b in zip([applied[0], *flows], flows)]
    assert max(steps[:4]) <= rate + 1e-9, (applied[:4], flows[:4])
    # the levels after it are the tank's now, not the last tag read before the cut
    levels = [m.msg.data for m in rig.probe.received("/tank/level", t_cont)]
    before = rig.probe.received("/tank/level")
    last_before = [m.msg.data for m in before if m.wall < t_stop][-1]
    if applied[0] == 0.0:  # the valve was shut for the last 4 s of the outage: 5 cm/s out of the tank at 0.4 m
        assert levels[0] < last_before - 0.05, (last_before, levels[:3])
    else:  # the tank kept its inflow: the level moved on from where it was, not frozen
        assert levels[0] != last_before, (last_before, levels[:3])
