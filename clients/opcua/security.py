"""The bridge's side of OPC UA security: which server it trusts, and errors that say what to do.

With ``policy = "Basic256Sha256"`` the bridge asks the server for its endpoints (GetEndpoints,
the one call OPC UA allows before security), takes the ``SignAndEncrypt`` (or ``Sign``)
endpoint of that policy and compares the certificate the server presents with the map's
``server_certificate`` file(s), byte for byte. A certificate it does not know is refused before
any session: it is saved under ``rejected_dir`` and the error names that file and the map key
that trusts it. A server that refuses the bridge's own certificate gets an error that names the
bridge's certificate file to trust on the server's side.

Imports asyncua and the bridge's certificate and map modules.
"""

from __future__ import annotations

from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from cryptography import x509

from clients.opcua.certs import der, describe, load_certificate, thumbprint
from clients.opcua.mapfile import Security


class SecurityRefusedError(Exception):
    """A connection refused for a reason that retrying alone will not change: the message says
    what to change (the bridge still retries, in case it is changed on the other side)."""


async def apply(client: Client, url: str, sec: Security, map_path: Path) -> None:
    """Set ``client``'s identity (user and password) and security policy; check the server."""
    client.application_uri = sec.application_uri
    if sec.user:
        client.set_user(sec.user)
        client.set_password(sec.password.reveal())
    if not sec.encrypted:
        return
    mode = getattr(ua.MessageSecurityMode, sec.mode)
    endpoints = await client.connect_and_get_server_endpoints()
    offered = [ep for ep in endpoints if ep.SecurityPolicyUri == SecurityPolicyBasic256Sha256.URI
               and ep.SecurityMode == mode]
    if not offered:
        have = sorted({f"{ep.SecurityPolicyUri.rsplit('#', 1)[-1]} {ep.SecurityMode.name}"
                       for ep in endpoints})
        raise SecurityRefusedError(
            f"{url} offers no {sec.policy} {sec.mode} endpoint (it offers: {', '.join(have)}): "
            f"enable it on the server or change [security] mode in {map_path}")
    presented = _first_certificate(offered[0].ServerCertificate)
    trusted = next((f for f in sec.server_certificates if der(load_certificate(f)) == presented),
                   None)
    if trusted is None:
        saved = _save_rejected(presented, sec.rejected_dir)
        names = ", ".join(str(f) for f in sec.server_certificates)
        raise SecurityRefusedError(
            f"{url} presented a certificate the bridge does not trust "
            f"({describe(x509.load_der_x509_certificate(presented))}); trusted: {names}. "
            f"If this is your plant's server, trust the file {saved}: add it to [security] "
            f"server_certificate in {map_path}")
    await client.set_security(SecurityPolicyBasic256Sha256, str(sec.certificate),
                              str(sec.private_key), server_certificate=str(trusted), mode=mode)


def explain(exc: BaseException, url: str, sec: Security) -> str | None:
    """A message for the refusals an operator must act on, else None."""
    if isinstance(exc, SecurityRefusedError):
        return str(exc)
    if isinstance(exc, ua.uaerrors.BadCertificateUntrusted | ua.uaerrors.BadSecurityChecksFailed
                  | ua.uaerrors.BadCertificateInvalid | ua.uaerrors.BadCertificateUriInvalid):
        if not sec.encrypted:
            return f"{url} refused the connection ({type(exc).__name__})"
        cert = load_certificate(sec.certificate)
        return (f"{url} refused the bridge's certificate {sec.certificate} (SHA-1 thumbprint "
                f"{thumbprint(der(cert))}, {type(exc).__name__}): trust that file on the "
                "server (for python -m clients.opcua_plant: copy it into the --trust "
                "directory); its application URI must be [security] application_uri "
                f"({sec.application_uri})")
    if isinstance(exc, ua.uaerrors.BadUserAccessDenied | ua.uaerrors.BadIdentityTokenInvalid
                  | ua.uaerrors.BadIdentityTokenRejected | ua.uaerrors.BadUserSignatureInvalid):
        who = f"user {sec.user!r}" if sec.user else "an anonymous bridge"
        return (f"{url} refused {who} ({type(exc).__name__}): check [security] user and "
                "password (password_env / password_file)")
    if isinstance(exc, ua.uaerrors.BadSecurityPolicyRejected | ua.uaerrors.BadSecurityModeRejected):
        return f"{url} rejected the security policy {sec.policy} {sec.mode}"
    if not sec.encrypted and "No matching endpoints" in str(exc):
        return (f"{url} offers no unencrypted endpoint: give the map a [security] table "
                "(certificate, private_key, server_certificate; see docs/opcua.md)")
    return None


def _first_certificate(chain: bytes) -> bytes:
    """The leaf of a DER certificate chain (a server may send its chain concatenated)."""
    if len(chain) > 4 and chain[0] == 0x30 and chain[1] == 0x82:
        return chain[:4 + int.from_bytes(chain[2:4], "big")]
    return chain


def _save_rejected(cert_der: bytes, rejected_dir: Path) -> Path:
    rejected_dir.mkdir(parents=True, exist_ok=True)
    path = rejected_dir / f"server-{thumbprint(cert_der)}.der"
    path.write_bytes(cert_der)
    return path
