"""Self-signed OPC UA application certificates (RSA 2048, SHA-256), made with ``cryptography``.

An OPC UA peer checks that the certificate's subjectAltName carries the application URI its
session announces (asyncua's validator: BadCertificateUriInvalid otherwise), and that the key
usages allow signing and encrypting. ``python -m tank_plant.opcua_certs DIR NAME URI
[--server]`` writes DIR/NAME_cert.der and DIR/NAME_key.pem (the key readable by its owner only).
"""
from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: Application URIs of the bridge and the PLC stand-in (their certificates' SAN).
BRIDGE_URI = "urn:tank-mpc:opcua-bridge"
STAND_IN_URI = "urn:tank-mpc:plc-stand-in"
VALID_DAYS = 365


@dataclass(frozen=True)
class CertificatePair:
    certificate: Path  # DER
    private_key: Path  # PEM, PKCS#8, unencrypted, mode 0600


def make_certificate(directory: Path, name: str, application_uri: str, server: bool = False,
                     hostnames: tuple[str, ...] | None = None, days: int = VALID_DAYS) -> CertificatePair:
    """Write a new key and a self-signed certificate for ``application_uri`` into ``directory``."""
    directory = Path(directory)
    hostnames = (socket.gethostname(), "localhost", "127.0.0.1") if hostnames is None else hostnames
    directory.mkdir(parents=True, exist_ok=True)
    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                         x509.NameAttribute(NameOID.ORGANIZATION_NAME, "tank-mpc")])
    alt_names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    for host in hostnames:
        try:
            alt_names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            alt_names.append(x509.DNSName(host))
    now = datetime.datetime.now(datetime.timezone.utc)
    certificate = (
        x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(alt_names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=True, key_encipherment=True,
                                     data_encipherment=True, key_agreement=False, key_cert_sign=True,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server else
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    pair = CertificatePair(directory / f"{name}_cert.der", directory / f"{name}_key.pem")
    pair.certificate.write_bytes(certificate.public_bytes(serialization.Encoding.DER))
    fd = os.open(pair.private_key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as handle:
        handle.write(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    return pair


#: The environment variable of the OPC UA password when no password file is given.
PASSWORD_VARIABLE = "TANK_OPCUA_PASSWORD"


def read_password(password_file: str | os.PathLike[str] | None, variable: str = PASSWORD_VARIABLE) -> str:
    """The password: the first line of ``password_file``, else the environment ``variable``
    (never a command-line argument, which any user of the machine can read in ps)."""
    if password_file:
        lines = Path(password_file).read_text().splitlines()
        password, where = (lines[0] if lines else ""), f"password file {password_file}"
    else:
        password, where = os.environ.get(variable, ""), f"environment variable {variable}"
    if not password:
        raise ValueError(f"no password: {where} is empty or unset")
    return password


def load_certificates(locations: list[Path]) -> list[x509.Certificate]:
    """The certificates (DER or PEM) of the files and directories ``locations`` (in a directory,
    the PEM files that hold no certificate, e.g. keys, are passed over)."""
    certificates = []
    for location in map(Path, locations):
        files = sorted(f for f in location.iterdir() if f.suffix.lower() in (".der", ".pem")) if location.is_dir() \
            else [location]
        for path in files:
            data = path.read_bytes()
            if location.is_dir() and data.startswith(b"-----") and b"BEGIN CERTIFICATE" not in data:
                continue  # a key beside the certificates
            certificates.append(x509.load_pem_x509_certificate(data) if data.startswith(b"-----")
                                else x509.load_der_x509_certificate(data))
    return certificates


class PinnedCertificates:
    """A peer certificate validator (asyncua's ``set_certificate_validator``): the certificate
    must be one of ``trusted`` (same SHA-256 fingerprint: self-signed application certificates
    are trusted one by one, as a PLC's trust list holds them), within its validity, and carry
    the application URI the peer announces."""

    def __init__(self, trusted: list[x509.Certificate]) -> None:
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

        self._fingerprints = {c.fingerprint(hashes.SHA256()) for c in trusted}
        self._basic = CertificateValidator(CertificateValidatorOptions.URI | CertificateValidatorOptions.TIME_RANGE)
        self.refused = 0

    async def __call__(self, certificate: x509.Certificate, app_description) -> None:
        from asyncua import ua
        from asyncua.common.utils import ServiceError

        try:
            await self._basic(certificate, app_description)
            if certificate.fingerprint(hashes.SHA256()) not in self._fingerprints:
                raise ServiceError(ua.StatusCodes.BadCertificateUntrusted)
        except ServiceError:
            self.refused += 1
            raise


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tank_plant.opcua_certs", description=__doc__.splitlines()[0])
    parser.add_argument("directory", type=Path)
    parser.add_argument("name", help="file name stem and common name, e.g. bridge")
    parser.add_argument("uri", help=f"application URI, e.g. {BRIDGE_URI}")
    parser.add_argument("--server", action="store_true", help="a server's certificate (serverAuth)")
    parser.add_argument("--host", action="append", default=[], help="DNS name or IP address (default: this host's name, localhost, 127.0.0.1)")
    args = parser.parse_args(argv)
    pair = make_certificate(args.directory, args.name, args.uri, args.server, tuple(args.host) or None)
    print(f"certificate: {pair.certificate}\nprivate key: {pair.private_key}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
