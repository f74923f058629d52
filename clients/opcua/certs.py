"""Certificates for OPC UA applications: make a self-signed pair, load one, name it.

    python -m clients.opcua.certs --out certs/ --name bridge --uri urn:evap:opcua-bridge
    python -m clients.opcua.certs --out certs/ --name plant --uri urn:evap:opcua-plant --server

writes ``certs/bridge-cert.der`` (the certificate, DER, what a peer trusts) and
``certs/bridge-key.pem`` (its private key, PEM, mode 0600, never shared). OPC UA wants the
application URI in the certificate's subject alternative names and the use (client or server
authentication) in its extended key usage; this module writes both. It owns no policy: what is
trusted is decided by the bridge (``clients.opcua.security``) and the plant server.

Imports only asyncua's certificate helpers and ``cryptography``.
"""

from __future__ import annotations

import argparse
import hashlib
import ipaddress
import os
import socket
from dataclasses import dataclass
from pathlib import Path

from asyncua.crypto import cert_gen
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID


@dataclass(frozen=True)
class CertPair:
    certificate: Path  # DER
    private_key: Path  # PEM, 0600
    application_uri: str


def default_hosts() -> tuple[str, ...]:
    """Loopback and this machine's name (asyncua checks a certificate for the latter)."""
    return ("127.0.0.1", "localhost", socket.gethostname())


def make_cert_pair(out: Path, name: str, application_uri: str, server: bool = False,
                   hosts: tuple[str, ...] | None = None, days: int = 365) -> CertPair:
    """A new RSA-2048 key and a self-signed certificate for ``application_uri`` in ``out``.

    ``server``: the certificate authenticates a server (the plant), else a client (the
    bridge). ``hosts`` go into the subject alternative names (IP addresses or DNS names).
    """
    out.mkdir(parents=True, exist_ok=True)
    key = cert_gen.generate_private_key()
    names: list[x509.GeneralName] = [x509.UniformResourceIdentifier(application_uri)]
    for h in dict.fromkeys(hosts or default_hosts()):
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    use = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = cert_gen.generate_self_signed_app_certificate(
        key, name, {"organizationName": "evap-metafilter"}, names, extended=use, days=days)
    pair = CertPair(out / f"{name}-cert.der", out / f"{name}-key.pem", application_uri)
    pair.certificate.write_bytes(cert.public_bytes(Encoding.DER))
    fd = os.open(pair.private_key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(cert_gen.dump_private_key_as_pem(key))
    return pair


def load_certificate(path: Path) -> x509.Certificate:
    """A certificate file, DER or PEM (decided by its content, not its name)."""
    data = path.read_bytes()
    if data.lstrip().startswith(b"-----BEGIN"):
        return x509.load_pem_x509_certificate(data)
    return x509.load_der_x509_certificate(data)


def der(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(Encoding.DER)


def thumbprint(cert_der: bytes) -> str:
    """SHA-1 of the DER certificate, as OPC UA tools display it (hex, upper case)."""
    return hashlib.sha1(cert_der).hexdigest().upper()  # noqa: S324 (a name, not a protection)


def describe(cert: x509.Certificate) -> str:
    """Subject, application URI and thumbprint: what an operator checks before trusting."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = ", ".join(san.get_values_for_type(x509.UniformResourceIdentifier)) or "none"
    except x509.ExtensionNotFound:
        uris = "none"
    return (f"subject {cert.subject.rfc4514_string()}, application URI {uris}, "
            f"SHA-1 thumbprint {thumbprint(der(cert))}")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(
        prog="python -m clients.opcua.certs",
        description="Make a self-signed OPC UA application certificate (DER) and its key (PEM, "
                    "0600): NAME-cert.der and NAME-key.pem in --out.")
    p.add_argument("--out", type=Path, required=True, help="directory to write into")
    p.add_argument("--name", required=True, help="file stem and common name, e.g. bridge")
    p.add_argument("--uri", required=True,
                   help="application URI; must equal the application's own (the bridge's map "
                        "[security] application_uri, the plant's --application-uri)")
    p.add_argument("--server", action="store_true", help="a server certificate (the plant)")
    p.add_argument("--host", action="append", default=None,
                   help="host name or IP in the certificate (repeatable; default 127.0.0.1, "
                        "localhost and this machine's name)")
    p.add_argument("--days", type=int, default=365)
    a = p.parse_args(argv)
    pair = make_cert_pair(a.out, a.name, a.uri, a.server, tuple(a.host or ()) or None, a.days)
    print(f"{pair.certificate}\n{pair.private_key}")
    print(describe(load_certificate(pair.certificate)))


if __name__ == "__main__":
    main()
