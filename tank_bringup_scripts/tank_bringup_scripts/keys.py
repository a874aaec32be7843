"""The stack's key material for its TLS links between hosts: a certificate authority of its own,
and per host a private key and a certificate signed by it (names and addresses in the SAN).

``python -m tank_bringup_scripts.keys ca DIR`` makes DIR/ca.pem and DIR/ca.key;
``python -m tank_bringup_scripts.keys host DIR NAME [--address IP ...] [--dns NAME ...]`` makes
DIR/NAME/ with host.key, host.pem and a copy of ca.pem: the directory to copy to host NAME and
hand to ``run`` / ``fleet`` as ``--keys``. Private keys are written 0600 (their directory
0700); ``--password-file`` encrypts the host's key. :func:`check_key_directory` is what a run
checks before it starts: every file there, readable, the key decrypted, the certificate its
own, signed by the directory's authority and valid now; else :class:`KeyFileError` naming
the file. Keys are ECDSA P-256, certificates SHA-256.
"""
from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_CERT, CA_KEY = "ca.pem", "ca.key"
HOST_CERT, HOST_KEY = "host.pem", "host.key"
#: Validity of a new authority and of a new host certificate [days].
CA_DAYS, HOST_DAYS = 3650, 825
PRIVATE_MODE, PRIVATE_DIR_MODE = 0o600, 0o700
ORGANIZATION = "tank stack"


class KeyFileError(Exception):
    """A key file that cannot be used; the message names the file."""


@dataclass(frozen=True)
class Authority:
    certificate: x509.Certificate
    key: ec.EllipticCurvePrivateKey


@dataclass(frozen=True)
class KeyDirectory:
    """The checked files of one host's ``--keys`` directory."""

    ca: Path
    certificate: Path
    key: Path
    host: str  # the certificate's common name


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.timezone.utc)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def new_authority(name: str = "tank stack CA", days: int = CA_DAYS,
                  not_before: datetime.datetime | None = None) -> Authority:
    """A self-signed authority that may sign host certificates only (path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    start = not_before or _now() - datetime.timedelta(minutes=5)
    certificate = (
        x509.CertificateBuilder().subject_name(_name(name)).issuer_name(_name(name))
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(start + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256()))
    return Authority(certificate, key)


def subject_alternative_names(addresses: list[str], dns: list[str]) -> list[x509.GeneralName]:
    """The SAN entries of a host: its IP addresses and DNS names (ValueError for a bad address)."""
    names: list[x509.GeneralName] = []
    for text in addresses:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(text)))
        except ValueError:
            raise ValueError(f"--address {text!r} is not an IP address") from None
    names += [x509.DNSName(d) for d in dns]
    return names


def issue_host_certificate(authority: Authority, name: str, addresses: list[str], dns: list[str] = (),
                           days: int = HOST_DAYS, not_before: datetime.datetime | None = None,
                           key: ec.EllipticCurvePrivateKey | None = None
                           ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new key of host ``name`` and its certificate, for both ends of a TLS link (server and
    client authentication), valid ``days`` from ``not_before`` (default: now)."""
    key = key or ec.generate_private_key(ec.SECP256R1())
    start = not_before or _now() - datetime.timedelta(minutes=5)
    builder = (
        x509.CertificateBuilder().subject_name(_name(name)).issuer_name(authority.certificate.subject)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(start + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(authority.key.public_key()),
                       critical=False))
    sans = subject_alternative_names(list(addresses), list(dns)) or [x509.DNSName(name)]
    builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return key, builder.sign(authority.key, hashes.SHA256())


def self_signed_certificate(name: str, addresses: list[str]) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A host certificate that signs itself (no authority): what an outsider can make."""
    own = new_authority(name)
    return issue_host_certificate(own, name, addresses, key=own.key)


# -- files ----------------------------------------------------------------------------------------

def _write_private(path: Path, data: bytes) -> None:
    """``data`` to ``path``, created 0600 (an existing file is replaced, never widened)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, PRIVATE_MODE)
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
    os.chmod(tmp, PRIVATE_MODE)
    os.replace(tmp, path)


def key_bytes(key: ec.EllipticCurvePrivateKey, password: bytes | None = None) -> bytes:
    encryption = (serialization.BestAvailableEncryption(password) if password
                  else serialization.NoEncryption())
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, encryption)


def certificate_bytes(certificate: x509.Certificate) -> bytes:
    return certificate.public_bytes(serialization.Encoding.PEM)


def write_key_directory(directory: Path, authority_certificate: x509.Certificate, key: ec.EllipticCurvePrivateKey,
                        certificate: x509.Certificate, password: bytes | None = None) -> None:
    """A host's ``--keys`` directory: host.key (0600), host.pem, ca.pem; the directory 0700."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, PRIVATE_DIR_MODE)
    _write_private(directory / HOST_KEY, key_bytes(key, password))
    (directory / HOST_CERT).write_bytes(certificate_bytes(certificate))
    (directory / CA_CERT).write_bytes(certificate_bytes(authority_certificate))


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such file ({what})") from None
    except IsADirectoryError:
        raise KeyFileError(f"{path}: is a directory, not the {what}") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot read the {what}: {exc.strerror}") from None


def load_certificate(path: Path, what: str = "certificate") -> x509.Certificate:
    data = _read(path, what)
    try:
        return x509.load_pem_x509_certificate(data)
    except ValueError as exc:
        raise KeyFileError(f"{path}: not a PEM certificate ({exc})") from None


def load_private_key(path: Path, password: bytes | None = None, what: str = "private key"):
    data = _read(path, what)
    try:
        return serialization.load_pem_private_key(data, password)
    except TypeError:
        if password is None:
            raise KeyFileError(f"{path}: the {what} is encrypted; give its password (--key-password-file)") from None
        raise KeyFileError(f"{path}: the {what} is not encrypted, but a password was given") from None
    except ValueError:
        if password is not None:
            raise KeyFileError(f"{path}: cannot decrypt the {what}: wrong password (or not a PEM key)") from None
        raise KeyFileError(f"{path}: not a PEM private key") from None


def load_authority(directory: Path) -> Authority:
    key = load_private_key(directory / CA_KEY, what="authority's private key")
    return Authority(load_certificate(directory / CA_CERT, "authority's certificate"), key)


def read_password(path: Path | None) -> bytes | None:
    """The password in the first line of ``path`` (None without a file)."""
    if path is None:
        return None
    password = _read(Path(path), "password file").splitlines()
    if not password or not password[0]:
        raise KeyFileError(f"{path}: the password file is empty")
    return password[0]


def _same_key(key, certificate: x509.Certificate) -> bool:
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return key.public_key().public_bytes(*fmt) == certificate.public_key().public_bytes(*fmt)


def validity(certificate: x509.Certificate) -> tuple[datetime.datetime, datetime.datetime]:
    """(not before, not after) in UTC (cryptography >= 42 names them *_utc; Ubuntu 24.04 has 41)."""
    if hasattr(certificate, "not_valid_before_utc"):
        return certificate.not_valid_before_utc, certificate.not_valid_after_utc
    utc = datetime.timezone.utc
    return certificate.not_valid_before.replace(tzinfo=utc), certificate.not_valid_after.replace(tzinfo=utc)


def check_key_directory(directory: Path, password: bytes | None = None,
                        now: datetime.datetime | None = None) -> tuple[KeyDirectory, object]:
    """The checked files of ``directory`` and the decrypted private key; KeyFileError names
    the file at fault: missing or unreadable, not PEM, wrong password, a certificate that
    does not match the key, not signed by ca.pem, or not valid now."""
    directory = Path(directory)
    if not directory.is_dir():
        raise KeyFileError(f"{directory}: no such key directory")
    ca_path, cert_path, key_path = directory / CA_CERT, directory / HOST_CERT, directory / HOST_KEY
    ca = load_certificate(ca_path, "authority's certificate")
    certificate = load_certificate(cert_path, "host certificate")
    key = load_private_key(key_path, password, "host's private key")
    if not _same_key(key, certificate):
        raise KeyFileError(f"{cert_path}: the certificate does not match the private key {key_path}")
    try:
        certificate.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise KeyFileError(f"{cert_path}: not signed by the authority of {ca_path}") from None
    now = now or _now()
    for path, cert in ((ca_path, ca), (cert_path, certificate)):
        start, end = validity(cert)
        if not start <= now <= end:
            raise KeyFileError(f"{path}: not valid now (valid from {start:%Y-%m-%d %H:%M} to {end:%Y-%m-%d %H:%M} UTC)")
    common = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return KeyDirectory(ca_path, cert_path, key_path, common[0].value if common else ""), key


# -- the command ----------------------------------------------------------------------------------

def make_authority(directory: Path, name: str, days: int, force: bool) -> Authority:
    if not force and ((directory / CA_KEY).exists() or (directory / CA_CERT).exists()):
        raise KeyFileError(f"{directory / CA_KEY}: an authority exists already here (--force replaces it, "
                           "and every host certificate it signed then stops working)")
    authority = new_authority(name, days)
    directory.mkdir(parents=True, exist_ok=True)
    _write_private(directory / CA_KEY, key_bytes(authority.key))
    (directory / CA_CERT).write_bytes(certificate_bytes(authority.certificate))
    return authority


def make_host(directory: Path, name: str, addresses: list[str], dns: list[str], days: int,
              password: bytes | None) -> Path:
    if not name or "/" in name or name in (".", ".."):
        raise ValueError(f"host name {name!r} cannot name a directory")
    authority = load_authority(directory)
    key, certificate = issue_host_certificate(authority, name, addresses, dns, days)
    target = directory / name
    write_key_directory(target, authority.certificate, key, certificate, password)
    return target


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="keys", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    ca = sub.add_parser("ca", help="make the stack's certificate authority: DIR/ca.pem, DIR/ca.key (0600)")
    ca.add_argument("directory", type=Path)
    ca.add_argument("--name", default="tank stack CA", help="the authority's common name")
    ca.add_argument("--days", type=int, default=CA_DAYS)
    ca.add_argument("--force", action="store_true", help="replace an existing authority")
    host = sub.add_parser("host", help="make host NAME's key and certificate in DIR/NAME/ (copy it to that host)")
    host.add_argument("directory", type=Path, help="the authority's directory (made by `keys ca`)")
    host.add_argument("name", help="the host's name (the certificate's common name and the directory's)")
    host.add_argument("--address", action="append", default=[], metavar="IP",
                      help="an IP address of the host, in the SAN (its peers check it); may be repeated")
    host.add_argument("--dns", action="append", default=[], metavar="NAME", help="a DNS name of the host, in the SAN")
    host.add_argument("--days", type=int, default=HOST_DAYS)
    host.add_argument("--password-file", type=Path, help="encrypt host.key with the password in this file")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.days < 1:
        parser.error("--days must be >= 1")
    try:
        if args.command == "ca":
            make_authority(args.directory, args.name, args.days, args.force)
            print(f"authority: {args.directory / CA_CERT}, its key {args.directory / CA_KEY} (0600; keep it here)")
        else:
            target = make_host(args.directory, args.name, args.address, args.dns, args.days,
                               read_password(args.password_file))
            print(f"host {args.name}: {target}/ ({HOST_KEY} 0600, {HOST_CERT}, {CA_CERT}); copy it to that host "
                  f"and run there with --keys {target.name}")
    except (KeyFileError, ValueError) as exc:
        print(f"keys: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
