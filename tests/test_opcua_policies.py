"""The OPC UA bridge's pure parts: tag scaling, the reading checks, the reconnect back-off, the
application certificates (no server, no rclpy)."""
import math

import pytest
from cryptography import x509

from tank_plant.opcua_certs import BRIDGE_URI, load_certificates, make_certificate
from tank_plant.opcua_tags import (
    BAD_STATUS, NOT_FINITE, OUT_OF_RANGE, STALE, Backoff, Reading, Scaling, check_reading,
)


def test_scaling_round_trip_and_bad_scales():
    mm = Scaling(scale=0.001, offset=0.0)  # a level tag in mm
    assert mm.to_engineering(1250.0) == pytest.approx(1.25)
    lpm = Scaling(scale=1.0 / 60000.0, offset=0.0)  # a flow tag in l/min
    assert lpm.to_raw(0.05) == pytest.approx(3000.0)
    shifted = Scaling(scale=2.0, offset=-0.5)
    for value in (-1.0, 0.0, 0.37, 12.5):
        assert shifted.to_engineering(shifted.to_raw(value)) == pytest.approx(value)
    for scale, offset in ((0.0, 0.0), (math.nan, 0.0), (1.0, math.inf)):
        with pytest.raises(ValueError, match="scale"):
            Scaling(scale, offset)


@pytest.mark.parametrize("reading, reason", [
    (Reading(raw=None, good=False, status="BadSensorFailure"), BAD_STATUS),
    (Reading(raw=0.5, good=False, status="UncertainLastUsableValue"), BAD_STATUS),
    (Reading(raw=math.nan, good=True), NOT_FINITE),
    (Reading(raw="0.5 m", good=True), NOT_FINITE),
    (Reading(raw=None, good=True), NOT_FINITE),
    (Reading(raw=-0.001, good=True), OUT_OF_RANGE),
    (Reading(raw=2.0001, good=True), OUT_OF_RANGE),
    (Reading(raw=1.0, good=True, age=3.5), STALE),
])
def test_readings_not_published_name_their_reason(reading, reason):
    assert check_reading(reading, Scaling(), 0.0, 2.0, max_age=2.0) == (None, reason)


def test_good_readings_are_scaled_and_the_age_check_can_be_off():
    assert check_reading(Reading(raw=1500.0, good=True, age=0.01), Scaling(0.001), 0.0, 2.0, 1.0) == (1.5, None)
    assert check_reading(Reading(raw=1.0, good=True, age=100.0), Scaling(), 0.0, 2.0, 0.0) == (1.0, None)
    assert check_reading(Reading(raw=2.0, good=True, age=None), Scaling(), 0.0, 2.0, 1.0) == (2.0, None)


def test_backoff_doubles_to_its_maximum_and_resets():
    backoff = Backoff(initial=0.5, factor=2.0, maximum=3.0)
    assert [backoff.next_delay() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    backoff.reset()
    assert backoff.next_delay() == 0.5
    for bad in ({"initial": 0.0}, {"initial": 5.0, "maximum": 1.0}, {"factor": 0.5}):
        with pytest.raises(ValueError, match="back-off"):
            Backoff(**bad)


def test_certificate_carries_the_application_uri_and_a_private_key(tmp_path):
    pair = make_certificate(tmp_path, "bridge", BRIDGE_URI, hostnames=("localhost", "127.0.0.1"))
    (cert,) = load_certificates([pair.certificate])
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.UniformResourceIdentifier) == [BRIDGE_URI]
    assert "localhost" in san.get_values_for_type(x509.DNSName)
    usage = cert.extensions.get_extension_for_class(x509.KeyUsage).value
    assert usage.digital_signature and usage.key_encipherment and usage.data_encipherment
    assert pair.private_key.stat().st_mode & 0o077 == 0
    assert len(load_certificates([tmp_path])) == 1  # a directory: its .der and .pem files
