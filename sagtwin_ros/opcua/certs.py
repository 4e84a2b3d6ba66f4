"""Self-signed OPC UA application certificates (RSA 2048, SHA-256) made with ``cryptography``.

OPC UA (Part 6, 6.2.2) wants an application instance certificate whose SubjectAltName holds the
application URI (and the host names). :func:`ensure_certificate` writes ``<name>_cert.der`` and
``<name>_key.pem`` (PKCS#8, unencrypted, mode 0600) into a directory and is idempotent: an
existing, still valid pair whose certificate names the same application URI is kept.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_bytes_atomic

SERVER_URI = "urn:sagtwin:dcs-sim"  #: application URI of the DCS simulator
CLIENT_URI = "urn:sagtwin:dcs-bridge"  #: application URI of the bridge client
_VALID_DAYS = 365
_RENEW_BEFORE = _dt.timedelta(days=7)


@dataclass(frozen=True)
class CertPair:
    """Paths of a certificate (DER) and its private key (PEM)."""

    cert: Path
    key: Path


def _hostnames() -> list[str]:
    names = ["localhost"]
    host = socket.gethostname()
    if host and host not in names:
        names.insert(0, host)
    return names


def _is_current(cert_path: Path, key_path: Path, app_uri: str) -> bool:
    try:
        cert = x509.load_der_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError):
        return False
    if cert.public_key().public_numbers() != key.public_key().public_numbers():  # type: ignore[union-attr]
        return False
    now = _dt.datetime.now(_dt.UTC)
    if not (cert.not_valid_before_utc <= now <= cert.not_valid_after_utc - _RENEW_BEFORE):
        return False
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    return app_uri in san.get_values_for_type(x509.UniformResourceIdentifier)


def ensure_certificate(
    directory: str | os.PathLike[str], name: str, app_uri: str, *, server: bool
) -> CertPair:
    """Return the certificate/key pair ``<name>_cert.der`` / ``<name>_key.pem`` in ``directory``,
    generating a new self-signed pair when missing, unreadable, expiring or for another URI.

    ``server`` selects the extended key usage (serverAuth or clientAuth).
    """
    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SagtwinError(f"cannot create the certificate directory {d}: {exc.strerror}") from None
    pair = CertPair(d / f"{name}_cert.der", d / f"{name}_key.pem")
    if _is_current(pair.cert, pair.key, app_uri):
        return pair

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    subject = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, name),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "sagtwin"),
        ]
    )
    now = _dt.datetime.now(_dt.UTC)
    alt: list[x509.GeneralName] = [x509.UniformResourceIdentifier(app_uri)]
    alt += [x509.DNSName(h) for h in _hostnames()]
    alt.append(x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
    builder = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=_VALID_DAYS))
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=True,
                key_encipherment=True,
                data_encipherment=True,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    cert = builder.sign(private_key=key, algorithm=hashes.SHA256())
    key_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    # Write the key first, readable by the owner only, then the certificate (each atomically).
    write_bytes_atomic(pair.key, key_pem, 0o600)
    write_bytes_atomic(pair.cert, cert.public_bytes(serialization.Encoding.DER))
    return pair


def ensure_server_certificate(directory: str | os.PathLike[str], app_uri: str = SERVER_URI) -> CertPair:
    """The DCS simulator's certificate pair in ``directory`` (``server_cert.der``, ``server_key.pem``)."""
    return ensure_certificate(directory, "server", app_uri, server=True)


def ensure_client_certificate(directory: str | os.PathLike[str], app_uri: str = CLIENT_URI) -> CertPair:
    """The bridge's certificate pair in ``directory`` (``client_cert.der``, ``client_key.pem``)."""
    return ensure_certificate(directory, "client", app_uri, server=False)
