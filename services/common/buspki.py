"""The bus's certificates: a CA, and one certificate per service whose common name is its role.

``BusCA.create()`` makes a CA; ``ca.issue(folder, common_name, hosts)`` writes a service's certificate and
key beside the CA's certificate and returns the ``BusSettings`` fields that use them. Common names come
from ``arcoord.common.busacl`` (``gateway``, ``decoder.<space>.<device>``...), which names the access rules
by them. Keys are ECDSA P-256: cheap to make at run time (one per per-device service) and accepted by rustls.
The CA's key signs certificates only; it never leaves the process or folder that issues them.
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from arcoord.common.errors import BusError

CA_VALIDITY_DAYS = 3650
CERT_VALIDITY_DAYS = 365
CLOCK_SKEW_S = 300  # certificates start this long before now, so a peer's slightly late clock accepts them
LOOPBACK_HOSTS = ("localhost", "127.0.0.1")


@dataclasses.dataclass(frozen=True)
class Identity:
    """PEM paths of the CA's certificate and of one service's certificate and key."""

    ca: Path
    cert: Path
    key: Path

    def bus_fields(self) -> dict[str, str]:
        """``BusSettings`` fields (``tls_ca``, ``tls_cert``, ``tls_key``)."""
        return {"tls_ca": str(self.ca), "tls_cert": str(self.cert), "tls_key": str(self.key)}

    def env(self) -> dict[str, str]:
        """The same as ``ARCOORD_BUS__*`` variables, for a child process."""
        return {f"ARCOORD_BUS__{name.upper()}": value for name, value in self.bus_fields().items()}


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    pkcs8 = serialization.PrivateFormat.PKCS8
    return key.private_bytes(serialization.Encoding.PEM, pkcs8, serialization.NoEncryption())


def _write_private(path: Path, data: bytes) -> None:
    """``data`` written readable by its owner only (a private key)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as file:
        file.write(data)


class BusCA:
    """A certificate authority of the bus: its key and self-signed certificate."""

    CERT_FILE = "ca.pem"
    KEY_FILE = "ca.key"

    def __init__(self, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate):
        self.key, self.cert = key, cert

    @classmethod
    def create(cls, common_name: str = "arcoord bus CA", validity_days: int = CA_VALIDITY_DAYS) -> BusCA:
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(_name(common_name))
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(seconds=CLOCK_SKEW_S))
            .not_valid_after(now + datetime.timedelta(days=validity_days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                    key_encipherment=False, data_encipherment=False, key_agreement=False,
                    encipher_only=False, decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256())
        )  # fmt: skip
        return cls(key, cert)

    @classmethod
    def load(cls, folder: Path | str) -> BusCA:
        """The CA written to ``folder`` by ``save``; ``BusError`` if it is not there."""
        folder = Path(folder)
        try:
            cert = x509.load_pem_x509_certificate((folder / cls.CERT_FILE).read_bytes())
            key = serialization.load_pem_private_key((folder / cls.KEY_FILE).read_bytes(), password=None)
        except (OSError, ValueError) as exc:
            raise BusError(f"no bus CA in {folder}: {exc}") from None
        return cls(key, cert)

    def save(self, folder: Path | str) -> Path:
        """The CA's certificate and key written to ``folder`` (the key readable by its owner only)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / self.CERT_FILE).write_bytes(self.cert_pem)
        _write_private(folder / self.KEY_FILE, _key_pem(self.key))
        return folder / self.CERT_FILE

    def issue_pem(
        self, common_name: str, hosts: tuple[str, ...] = LOOPBACK_HOSTS, validity_days: int = CERT_VALIDITY_DAYS,
    ) -> tuple[bytes, bytes]:  # fmt: skip
        """(certificate, key) PEM of a new certificate for ``common_name``, valid as server and client for ``hosts``
        (its names and addresses, checked by whoever connects to it)."""
        key = ec.generate_private_key(ec.SECP256R1())
        now = datetime.datetime.now(datetime.timezone.utc)
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(self.cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(seconds=CLOCK_SKEW_S))
            .not_valid_after(min(now + datetime.timedelta(days=validity_days), self.cert.not_valid_after_utc))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]), critical=False)
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), critical=False)
            .sign(self.key, hashes.SHA256())
        )
        return cert.public_bytes(serialization.Encoding.PEM), _key_pem(key)

    @property
    def cert_pem(self) -> bytes:
        return self.cert.public_bytes(serialization.Encoding.PEM)

    def issue(
        self, folder: Path | str, common_name: str, hosts: tuple[str, ...] = LOOPBACK_HOSTS,
        validity_days: int = CERT_VALIDITY_DAYS,
    ) -> Identity:  # fmt: skip
        """``issue_pem``'s certificate and key written to ``folder`` beside the CA's certificate."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        cert_pem, key_pem = self.issue_pem(common_name, hosts, validity_days)
        ca_path = folder / self.CERT_FILE
        if ca_path.exists() and ca_path.read_bytes() != self.cert_pem:
            # the certificates beside it would be checked against the wrong CA, and refused
            raise BusError(f"{ca_path} is another CA's certificate: issue into a folder of this CA's own")
        ca_path.write_bytes(self.cert_pem)
        cert_path, key_path = folder / f"{common_name}.pem", folder / f"{common_name}.key"
        cert_path.write_bytes(cert_pem)
        _write_private(key_path, key_pem)
        return Identity(ca_path, cert_path, key_path)


def common_name_of(cert_path: Path | str) -> str:
    """The common name of the PEM certificate at ``cert_path``."""
    cert = x509.load_pem_x509_certificate(Path(cert_path).read_bytes())
    return cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
