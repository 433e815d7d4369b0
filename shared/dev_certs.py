"""X.509 objects of the development CA: the CA, one leaf certificate per role, their names (pure).

Everything here builds or checks :mod:`cryptography` objects in memory; writing them to disk
(and the file modes) is :mod:`etpo.shared.secure`'s job. The profile is the one rustls, and so
Zenoh, accepts: EC P-256 keys, ECDSA with SHA-256, a CA with ``pathlen:0`` that may only sign
certificates and CRLs, and leaves for TLS server and client authentication whose subject
alternative names list every name or address a node is reached at.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import re
from collections.abc import Sequence

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from etpo.shared.errors import InputError

__all__ = [
    "BACKDATE",
    "ORGANIZATION",
    "ROLES",
    "VALIDITY",
    "build_ca",
    "build_leaf",
    "cert_pem",
    "check_ca",
    "key_pem",
    "load_ca",
    "new_key",
    "parse_san",
    "role_sans",
]

#: The certificate of each role: ``router.pem``, ``sensor.pem``, ``observer.pem``.
ROLES = ("router", "sensor", "observer")
ORGANIZATION = "etpo development"
#: Lifetime of the CA and of every leaf (825 days, the longest that browsers and Apple accept).
VALIDITY = dt.timedelta(days=825)
#: ``notBefore`` is set this far in the past, so a host whose clock is slightly behind accepts a new certificate.
BACKDATE = dt.timedelta(minutes=5)

# An LDH host name: dot-separated labels of letters, digits and inner hyphens, 1-63 characters each.
_LABEL = r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)"
_DNS_NAME = re.compile(rf"{_LABEL}(\.{_LABEL})*\.?")


def parse_san(text: str) -> x509.GeneralName:
    """One subject alternative name from ``IP:ADDRESS`` or ``DNS:NAME``.

    Raises
    ------
    InputError
        If the prefix is neither ``IP:`` nor ``DNS:``, the address is not an IPv4/IPv6 address,
        or the name is not a valid host name.
    """
    kind, sep, value = text.partition(":")
    if not sep or kind not in ("IP", "DNS"):
        raise InputError(f"SAN {text!r} must start with IP: or DNS: (e.g. IP:192.0.2.10, DNS:router.example.org)")
    if kind == "IP":
        try:
            return x509.IPAddress(ipaddress.ip_address(value))
        except ValueError:
            raise InputError(f"SAN {text!r}: {value!r} is not an IPv4 or IPv6 address") from None
    if len(value) > 253 or not _DNS_NAME.fullmatch(value):
        raise InputError(f"SAN {text!r}: {value!r} is not a host name (letters, digits, '-' and '.')")
    return x509.DNSName(value.rstrip("."))


def role_sans(role: str, extra: Sequence[str] = ()) -> list[x509.GeneralName]:
    """The SANs of ``role``'s certificate: loopback, the role's names, then ``extra`` (deduplicated, in order)."""
    texts = ["DNS:localhost", "IP:127.0.0.1", "IP:::1", f"DNS:{role}", f"DNS:etpo-{role}", *extra]
    names: list[x509.GeneralName] = []
    for text in texts:
        name = parse_san(text)
        if name not in names:
            names.append(name)
    return names


def new_key() -> ec.EllipticCurvePrivateKey:
    """A fresh EC P-256 private key."""
    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def build_ca(key: ec.EllipticCurvePrivateKey, now: dt.datetime, validity: dt.timedelta = VALIDITY) -> x509.Certificate:
    """A self-signed CA certificate for ``key``, valid from ``now - BACKDATE`` to ``now + validity``.

    Its CN carries the creation time (``etpo development CA 20260101T000000Z``), so two dev CAs
    are told apart by name. ``pathlen:0``: it signs leaves only.
    """
    name = _name(f"etpo development CA {now.astimezone(dt.UTC):%Y%m%dT%H%M%SZ}")
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    return (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE)
        .not_valid_after(now + validity)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(ca=True), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )


def _key_usage(*, ca: bool) -> x509.KeyUsage:
    """A CA signs certificates and CRLs; a leaf signs its TLS handshakes (digital signature)."""
    return x509.KeyUsage(
        digital_signature=not ca,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def build_leaf(
    role: str,
    key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
    sans: Sequence[x509.GeneralName],
    now: dt.datetime,
    validity: dt.timedelta = VALIDITY,
) -> x509.Certificate:
    """``role``'s certificate (CN ``etpo-ROLE``) for ``key``, signed by the CA, for TLS server and client auth.

    It ends at ``now + validity`` or when the CA does, whichever is first: a chain is never
    valid longer than its CA.
    """
    ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    return (
        x509.CertificateBuilder()
        .subject_name(_name(f"etpo-{role}"))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - BACKDATE)
        .not_valid_after(min(now + validity, ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(ca=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .add_extension(x509.SubjectAlternativeName(list(sans)), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )


def key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    """``key`` as an unencrypted PKCS#8 PEM (``BEGIN PRIVATE KEY``), as ``openssl genpkey`` writes it."""
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def cert_pem(cert: x509.Certificate) -> bytes:
    """``cert`` as PEM."""
    return cert.public_bytes(serialization.Encoding.PEM)


def load_ca(cert_data: bytes, key_data: bytes, where: str) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    """Parse an existing CA certificate and its key (``where`` names them in errors).

    Raises
    ------
    InputError
        If either does not parse, or the key is not an unencrypted EC private key.
    """
    try:
        cert = x509.load_pem_x509_certificate(cert_data)
    except ValueError:
        raise InputError(f"{where}/ca.pem is not a PEM certificate") from None
    try:
        key = serialization.load_pem_private_key(key_data, password=None)
    except (ValueError, TypeError):
        raise InputError(f"{where}/ca-key.pem is not an unencrypted PEM private key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise InputError(f"{where}/ca-key.pem is not an EC private key")
    return cert, key


def check_ca(cert: x509.Certificate, key: ec.EllipticCurvePrivateKey, now: dt.datetime, where: str) -> None:
    """Check that an existing CA can sign new leaves: a CA certificate, of this key, not expired.

    Raises
    ------
    InputError
        Naming what is wrong and what to do (remove ``ca.pem`` and ``ca-key.pem`` for a new CA).
    """
    fix = "remove ca.pem and ca-key.pem to make a new CA (and hand out the new ca.pem)"
    try:
        constraints = cert.extensions.get_extension_for_class(x509.BasicConstraints).value
        cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier)
    except x509.ExtensionNotFound:
        raise InputError(f"{where}/ca.pem is not a CA certificate made by etpo dev-ca: {fix}") from None
    if not constraints.ca:
        raise InputError(f"{where}/ca.pem is not a CA certificate: {fix}")
    if cert.public_key() != key.public_key():
        raise InputError(f"{where}/ca-key.pem is not the key of {where}/ca.pem: {fix}")
    if cert.not_valid_after_utc <= now:
        raise InputError(f"the CA in {where}/ca.pem expired on {cert.not_valid_after_utc:%Y-%m-%d}: {fix}")
