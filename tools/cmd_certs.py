"""``srpt certs init DIR``: a certificate authority and one certificate per node role, for mTLS.

Writes ``DIR/ca.pem`` (the CA's certificate, to every host), ``DIR/ca-key.pem`` (the CA's
private key: keep it off the hosts, it only signs further certificates) and, per role,
``DIR/ROLE.pem`` and ``DIR/ROLE-key.pem`` (copy each pair only to the host of that role).
The roles are the node names of :mod:`common.zenoh_security` (vehicle, operator, netem,
viewer); a certificate's common name (CN) is its role, which is how the proxy's access
control (``zenoh.acl``) tells the nodes apart. Each certificate also names the host names
and IP addresses given by ``--san`` (subject alternative names): a node connecting to
``tls/HOST:PORT`` checks that the proxy's certificate names HOST.

Keys are ECDSA P-256 (PKCS #8, unencrypted, file mode 0600); certificates are valid for
``--days`` days. Existing files are never overwritten without ``--force``.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import os
from pathlib import Path

from common.zenoh_security import CA_FILE, ROLES, cert_file, key_file

CA_KEY_FILE = "ca-key.pem"
DEFAULT_SANS = ("localhost", "127.0.0.1")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certs", help="make the CA and per-role certificates for Zenoh mTLS",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    csub = p.add_subparsers(dest="certs_command", metavar="ACTION")
    csub.required = True
    init = csub.add_parser("init", help="make DIR/ca.pem and DIR/ROLE.pem, DIR/ROLE-key.pem",
                           description=__doc__,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
    init.add_argument("dir", type=Path, metavar="DIR")
    init.add_argument("--san", action="append", default=None, metavar="HOST_OR_IP",
                      help="host name or IP address the certificates name (repeatable; "
                           "default: localhost and 127.0.0.1)")
    init.add_argument("--days", type=int, default=365, help="validity, days (default 365)")
    init.add_argument("--force", action="store_true", help="overwrite existing files")
    init.set_defaults(func=cmd_init)


def cmd_init(args: argparse.Namespace) -> int:
    written = make_certs(args.dir, sans=tuple(args.san) if args.san else DEFAULT_SANS,
                         days=args.days, force=args.force)
    for path in written:
        print(path)
    return 0


def make_certs(directory: str | Path, roles: tuple[str, ...] = ROLES,
               sans: tuple[str, ...] = DEFAULT_SANS, days: int = 365,
               force: bool = False) -> list[Path]:
    """Write the CA and one certificate/key pair per role into ``directory``; the paths.

    ValueError (before anything is written) if a file exists and not ``force``, a SAN is
    empty or ``days`` < 1.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if days < 1:
        raise ValueError(f"--days must be ≥ 1, got {days}")
    if not sans or not all(isinstance(s, str) and s.strip() for s in sans):
        raise ValueError(f"bad --san list {list(sans)!r}")
    out = Path(directory).expanduser()
    targets = [out / CA_FILE, out / CA_KEY_FILE]
    for role in roles:
        targets += [out / cert_file(role), out / key_file(role)]
    existing = [str(p) for p in targets if p.exists()]
    if existing and not force:
        raise ValueError(f"refusing to overwrite {', '.join(existing)} (use --force)")
    out.mkdir(parents=True, exist_ok=True)

    def names() -> list[x509.GeneralName]:
        result: list[x509.GeneralName] = []
        for s in sans:
            try:
                result.append(x509.IPAddress(ipaddress.ip_address(s)))
            except ValueError:
                result.append(x509.DNSName(s))
        return result

    now = datetime.datetime.now(datetime.UTC)
    not_before, not_after = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "srpt-teleop CA")])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(not_before).not_valid_after(not_after)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(
                   digital_signature=True, key_cert_sign=True, crl_sign=True,
                   content_commitment=False, key_encipherment=False, data_encipherment=False,
                   key_agreement=False, encipher_only=False, decipher_only=False),
                   critical=True)
               .add_extension(ca_ski, critical=False)
               .sign(ca_key, hashes.SHA256()))
    written = [_write(out / CA_FILE, ca_cert.public_bytes(serialization.Encoding.PEM), False),
               _write(out / CA_KEY_FILE, _key_pem(ca_key), True)]
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
                .issuer_name(ca_name).public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(not_before).not_valid_after(not_after)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(
                    digital_signature=True, key_cert_sign=False, crl_sign=False,
                    content_commitment=False, key_encipherment=False, data_encipherment=False,
                    key_agreement=False, encipher_only=False, decipher_only=False),
                    critical=True)
                # a node may listen (server) or connect (client): both uses
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .add_extension(x509.SubjectAlternativeName(names()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(
                    ca_ski), critical=False)
                .sign(ca_key, hashes.SHA256()))
        written.append(_write(out / cert_file(role),
                              cert.public_bytes(serialization.Encoding.PEM), False))
        written.append(_write(out / key_file(role), _key_pem(key), True))
    return written


def _key_pem(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, private: bool) -> Path:
    """Write ``data``; a private key is created with mode 0600 (never readable by others,
    not even for a moment) and an existing file's mode is reset to it."""
    mode = 0o600 if private else 0o644
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
    finally:
        os.close(fd)
    return path
