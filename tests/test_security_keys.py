"""The TLS mode's key material and plan, without DDS: ``python -m tank_bringup_scripts.keys``
makes an authority and host key directories (private keys 0600), the checks a run makes
before it starts name the file at fault, ``run`` and ``fleet`` refuse to start on bad keys or
inconsistent options, and the Fast DDS profile and the tunnel's configuration say what the
design says (docs/security.md).
"""
from __future__ import annotations

import datetime
import ipaddress
import stat
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from cryptography import x509

from tank_bringup_scripts import keys
from tank_bringup_scripts.secure_links import (
    FASTDDS_NS, LOOPBACK, SLOTS, Host, Plan, TunnelFiles, metatraffic_port, parse_peer, participant_profile,
    tunnel_configuration)
from tank_plant.params import package_config

SCRIPT_TIMEOUT = 60  # s, for a script that must refuse to start


def _keys(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tank_bringup_scripts.keys", *args], capture_output=True, text=True,
                          timeout=SCRIPT_TIMEOUT)


@pytest.fixture
def authority_dir(tmp_path) -> Path:
    directory = tmp_path / "ca"
    assert _keys("ca", str(directory)).returncode == 0
    return directory


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_keys_command_makes_an_authority_and_host_directories(authority_dir):
    result = _keys("host", str(authority_dir), "alpha", "--address", "10.1.2.3", "--dns", "alpha.lan")
    assert result.returncode == 0, result.stderr
    host = authority_dir / "alpha"
    assert _mode(authority_dir / "ca.key") == 0o600 and _mode(host / "host.key") == 0o600
    assert _mode(host) == 0o700
    checked, _key = keys.check_key_directory(host)
    assert checked.host == "alpha"
    cert = x509.load_pem_x509_certificate((host / "host.pem").read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("10.1.2.3")]
    assert san.get_values_for_type(x509.DNSName) == ["alpha.lan"]
    assert (host / "ca.pem").read_bytes() == (authority_dir / "ca.pem").read_bytes()
    again = _keys("ca", str(authority_dir))
    assert again.returncode == 2 and "exists already" in again.stderr  # never replaced silently


def test_keys_command_bad_input(authority_dir, tmp_path):
    result = _keys("host", str(authority_dir), "beta", "--address", "not-an-ip")
    assert result.returncode == 2 and "not an IP address" in result.stderr
    assert not (authority_dir / "beta").exists()
    result = _keys("host", str(tmp_path / "nowhere"), "beta")
    assert result.returncode == 2 and "ca.key" in result.stderr


def _host_dir(authority_dir: Path, name: str = "alpha", password_file: Path | None = None) -> Path:
    args = ["host", str(authority_dir), name, "--address", "10.1.2.3"]
    if password_file is not None:
        args += ["--password-file", str(password_file)]
    assert _keys(*args).returncode == 0
    return authority_dir / name


def test_check_key_directory_names_the_file_at_fault(authority_dir, tmp_path):
    host = _host_dir(authority_dir)
    key = host / "host.key"
    good_key = key.read_bytes()
    key.unlink()
    with pytest.raises(keys.KeyFileError, match=f"{key}: no such file"):
        keys.check_key_directory(host)
    key.mkdir()  # unreadable as a file (root reads files whatever their mode)
    with pytest.raises(keys.KeyFileError, match=f"{key}: is a directory"):
        keys.check_key_directory(host)
    key.rmdir()
    other = _host_dir(authority_dir, "gamma")
    key.write_bytes((other / "host.key").read_bytes())  # another host's key
    with pytest.raises(keys.KeyFileError, match="does not match the private key"):
        keys.check_key_directory(host)
    key.write_bytes(good_key)
    (host / "host.pem").write_text("not a certificate\n")
    with pytest.raises(keys.KeyFileError, match=f"{host / 'host.pem'}: not a PEM certificate"):
        keys.check_key_directory(host)


def test_check_key_directory_password(authority_dir, tmp_path):
    password = tmp_path / "password"
    password.write_text("correct horse\n")
    host = _host_dir(authority_dir, password_file=password)
    assert b"ENCRYPTED" in (host / "host.key").read_bytes()
    keys.check_key_directory(host, keys.read_password(password))
    with pytest.raises(keys.KeyFileError, match=f"{host / 'host.key'}: cannot decrypt .* wrong password"):
        keys.check_key_directory(host, b"wrong")
    with pytest.raises(keys.KeyFileError, match="is encrypted; give its password"):
        keys.check_key_directory(host)


def test_check_key_directory_authority_and_validity(tmp_path):
    authority = keys.new_authority()
    other = keys.new_authority("another CA")
    key, cert = keys.issue_host_certificate(other, "alpha", ["10.1.2.3"])
    keys.write_key_directory(tmp_path / "other", authority.certificate, key, cert)
    with pytest.raises(keys.KeyFileError, match="not signed by the authority"):
        keys.check_key_directory(tmp_path / "other")
    start = datetime.datetime.now(datetime.timezone.utc) - datetime.timedelta(days=30)
    key, cert = keys.issue_host_certificate(authority, "alpha", ["10.1.2.3"], days=1, not_before=start)
    keys.write_key_directory(tmp_path / "expired", authority.certificate, key, cert)
    with pytest.raises(keys.KeyFileError, match="host.pem: not valid now"):
        keys.check_key_directory(tmp_path / "expired")


@pytest.mark.parametrize("script", ["run", "fleet"])
def test_scripts_refuse_to_start_on_bad_keys(authority_dir, tmp_path, script):
    host = _host_dir(authority_dir)
    (host / "host.pem").write_bytes((_host_dir(authority_dir, "gamma") / "host.pem").read_bytes())
    result = subprocess.run([sys.executable, "-m", f"tank_bringup_scripts.{script}", "--keys", str(host),
                             "--peers", "10.9.9.9:17500"], capture_output=True, text=True, timeout=SCRIPT_TIMEOUT)
    assert result.returncode == 2, result.stderr
    assert f"{host / 'host.pem'}: the certificate does not match the private key" in result.stderr
    assert "node logs" not in result.stderr  # nothing started
    result = subprocess.run([sys.executable, "-m", f"tank_bringup_scripts.{script}", "--keys", str(tmp_path / "none"),
                             "--peers", "10.9.9.9:17500"], capture_output=True, text=True, timeout=SCRIPT_TIMEOUT)
    assert result.returncode == 2 and "no such key directory" in result.stderr


@pytest.mark.parametrize("argv, message", [
    (["--peers", "10.0.0.2"], "--peers needs --keys"),
    (["--keys", "K", "--peers", "10.0.0.2", "--network-discovery"], "exclude each other"),
    (["--keys", "K"], "--keys needs --peers"),
    (["--keys", "K", "--peers", "10.0.0.2:17405"], "overlap"),
    (["--keys", "K", "--peers", "10.0.0.2:port"], "is not a number"),
    (["--keys", "K", "--peers", "10.0.0.2:80"], "out of range"),
])
def test_scripts_refuse_inconsistent_options(argv, message):
    result = subprocess.run([sys.executable, "-m", "tank_bringup_scripts.run", *argv], capture_output=True, text=True,
                            timeout=SCRIPT_TIMEOUT)
    assert result.returncode == 2 and message in result.stderr, result.stderr


def _q(tag: str) -> str:
    return f"{{{FASTDDS_NS}}}{tag}"


def test_participant_profile():
    """One TCPv4 transport on 127.0.0.1 on the slot's port, no builtin transport; initial peers
    the higher ports of all hosts; the base profile's writer profiles kept."""
    base = package_config("tank_bringup_scripts", "fastdds_discovery.xml").read_text()
    plan = Plan(17400, (parse_peer("10.0.0.2:17500"), parse_peer("host3:17300")))
    root = ET.fromstring(participant_profile(base, plan, 2, 7))
    descriptors = root.findall(f"{_q('transport_descriptors')}/{_q('transport_descriptor')}")
    assert len(descriptors) == 1
    d = descriptors[0]
    assert d.findtext(_q("type")) == "TCPv4"
    assert [a.text for a in d.iter(_q("address"))] == [LOOPBACK]
    assert d.findtext(f"{_q('listening_ports')}/{_q('port')}") == str(17400 + SLOTS + 2)
    rtps = root.find(f"{_q('participant')}/{_q('rtps')}")
    assert rtps.findtext(_q("useBuiltinTransports")) == "false"
    peers = rtps.findall(f"{_q('builtin')}/{_q('initialPeersList')}/{_q('locator')}/{_q('tcpv4')}")
    ports = sorted(int(p.findtext(_q("physical_port"))) for p in peers)
    expected = sorted(p for p in plan.participant_ports() if p > 17400 + SLOTS + 2)
    assert ports == expected and 17300 + SLOTS not in ports and 17500 + SLOTS in ports
    assert {p.findtext(_q("address")) for p in peers} == {LOOPBACK}
    assert {p.findtext(_q("port")) for p in peers} == {str(metatraffic_port(7))}
    assert {w.get("profile_name") for w in root.findall(_q("data_writer"))} == {"tank_stack_writer", "service"}
    with pytest.raises(ValueError, match="at most"):
        participant_profile(base, plan, SLOTS, 7)


def test_participant_profile_replaces_a_localhost_base():
    """A base profile that keeps the stack on one host (UDP on loopback, other hosts'
    participants ignored) becomes the TLS mode's: its transports and filters are gone."""
    base = f"""<profiles xmlns="{FASTDDS_NS}">
      <transport_descriptors><transport_descriptor><transport_id>udp_lo</transport_id><type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList></transport_descriptor></transport_descriptors>
      <participant profile_name="p" is_default_profile="true"><rtps>
        <ignore_participant_flags>FILTER_DIFFERENT_HOST</ignore_participant_flags>
        <userTransports><transport_id>udp_lo</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin><initialPeersList><locator><udpv4><address>127.0.0.1</address></udpv4></locator></initialPeersList>
        </builtin></rtps></participant></profiles>"""
    root = ET.fromstring(participant_profile(base, Plan(17400, (parse_peer("10.0.0.2:17500"),)), 0, 7))
    assert [d.findtext(_q("type")) for d in root.iter(_q("transport_descriptor"))] == ["TCPv4"]
    rtps = root.find(f"{_q('participant')}/{_q('rtps')}")
    assert [t.text for t in rtps.iter(_q("transport_id"))] == ["tank_tls_tcp"]
    assert not list(root.iter(_q("ignore_participant_flags"))) and not list(root.iter(_q("udpv4")))
    assert rtps.findtext(_q("useBuiltinTransports")) == "false"


def test_tunnel_configuration(tmp_path):
    """Both ends verify the chain against the authority, TLS 1.3 only; each client checks that
    the peer's certificate names the address it connects to."""
    plan = Plan(17400, (Host("10.0.0.2", 17500), Host("host3", 17600)))
    files = TunnelFiles(tmp_path / "ca.pem", tmp_path / "host.pem", tmp_path / "host.key", tmp_path / "log")
    lines = tunnel_configuration(plan, files).splitlines()
    for line in ("verifyChain = yes", "requireCert = yes", "sslVersionMin = TLSv1.3", f"CAfile = {files.ca}"):
        assert line in lines
    assert lines.count("[in0]") == 1 and "accept = 0.0.0.0:17400" in lines and f"connect = {LOOPBACK}:{17400 + SLOTS}" in lines
    assert lines.count("checkIP = 10.0.0.2") == SLOTS and lines.count("checkHost = host3") == SLOTS
    assert f"accept = {LOOPBACK}:{17500 + SLOTS}" in lines and "connect = 10.0.0.2:17500" in lines
