"""``pe-agent certs``: the team's certificate authority and one key + certificate per robot.

    pe-agent certs --out tls --robots base,pursuer1,pursuer2,evader0,operator \\
        --hosts base=10.0.0.10,pursuer1=10.0.0.11,pursuer2=10.0.0.12,evader0=10.0.0.20

Zenoh's TLS links (rustls) check the certificate a peer presents against the *name the
connecting side dialled*: ``tls/10.0.0.11:7447`` needs the IP address 10.0.0.11 in the
certificate's subject alternative names, ``tls/pursuer1.local:7447`` the DNS name
``pursuer1.local``. The common name is never looked at for that, so a certificate with only a
CN never connects. Every certificate made here carries the DNS names ``<name>`` and
``<name>.local`` and every ``--hosts`` entry of its name (IP addresses as IP SANs, anything
else as DNS names), is valid for both the server and the client side of mutual TLS, and has
the robot's name as CN (what ``Link.auth_identifier`` and ACL ``cert_common_names`` see).

Written under ``--out``: ``ca.pem`` and ``ca.key`` (keep the key off the robots), and one
folder per name holding what ``deploy/zenoh/peer-tls.json5`` reads from ``/etc/pe-agent/tls``:
``ca.pem``, ``robot.pem``, ``robot.key``. Keys are mode 0600. Existing files are never
overwritten without ``--force``; ``--reuse-ca`` signs new robots with the CA already there.
Needs ``cryptography`` (``pip install 'pe-agent[field]'``).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import os
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

INSTALL_HINT = "pe-agent certs needs the 'cryptography' package: pip install 'pe-agent[field]'"
_NAME = re.compile(r"^[a-z0-9]([a-z0-9-]{0,61}[a-z0-9])?$")


class CertError(ValueError):
    """A bad name, host or output folder, said in one line."""


@dataclass(frozen=True, slots=True)
class CertConfig:
    """Validity and key choices (days; ECDSA P-256 is what rustls and every peer accept)."""

    ca_days: int = 3650  # the CA outlives the robots' certificates: re-issue robots, not the team
    days: int = 825  # robot certificates: the longest lifetime common TLS stacks accept
    backdate_days: int = 1  # robots without a battery clock boot in the past: valid from yesterday
    ca_name: str = "pe-agent team CA"


@dataclass(frozen=True, slots=True)
class Identity:
    """One endpoint's certificate subject: its name (CN) and subject alternative names."""

    name: str
    dns: tuple[str, ...]
    ips: tuple[str, ...]


def identities(robots: Sequence[str], hosts: Sequence[str] = ()) -> list[Identity]:
    """The certificate subjects for ``robots`` (names) and ``hosts`` (``name=ip-or-dns``
    items, a name may repeat); raises :class:`CertError` on a bad or unknown name."""
    names: list[str] = []
    for raw in robots:
        name = raw.strip().lower()
        if not name:
            continue
        if not _NAME.match(name):
            raise CertError(f"--robots: {raw!r} is not a host name (letters, digits, '-')")
        if name in names:
            raise CertError(f"--robots: {name} is given twice")
        names.append(name)
    if not names:
        raise CertError("--robots: give at least one name, e.g. --robots pursuer1,pursuer2,evader0")
    extra: dict[str, list[str]] = {n: [] for n in names}
    for item in hosts:
        name, sep, host = item.partition("=")
        name, host = name.strip().lower(), host.strip()
        if not sep or not host:
            raise CertError(f"--hosts: expected name=address, got {item!r}")
        if name not in extra:
            raise CertError(f"--hosts: {name!r} is not one of --robots ({', '.join(names)})")
        extra[name].append(host)
    out = []
    for name in names:
        dns, ips = [name, f"{name}.local"], []
        for host in extra[name]:
            try:
                ips.append(str(ipaddress.ip_address(host)))
            except ValueError:
                if not all(_NAME.match(label) for label in host.lower().split(".")):
                    raise CertError(f"--hosts: {host!r} is neither an IP address nor a DNS name") from None
                dns.append(host.lower())
        out.append(Identity(name, tuple(dict.fromkeys(dns)), tuple(dict.fromkeys(ips))))
    return out


def _new_key() -> ec.EllipticCurvePrivateKey:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def make_ca(cfg: CertConfig, now: dt.datetime) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA that may sign end-entity certificates only (path length 0)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _new_key()
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cfg.ca_name)])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=cfg.backdate_days))
        .not_valid_after(now + dt.timedelta(days=cfg.ca_days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True
        )
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_robot_cert(
    who: Identity,
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    cfg: CertConfig,
    now: dt.datetime,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A key and a certificate for ``who``, signed by the CA, for both ends of mutual TLS."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _new_key()
    sans: list[x509.GeneralName] = [x509.DNSName(d) for d in who.dns]
    sans += [x509.IPAddress(ipaddress.ip_address(i)) for i in who.ips]
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, who.name)]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(days=cfg.backdate_days))
        .not_valid_after(now + dt.timedelta(days=cfg.days))
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(True, False, False, False, False, False, False, False, False), critical=True
        )
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def _write(path: Path, data: bytes, secret: bool) -> None:
    """Write ``data``; a secret is created 0600 (never readable by others, even briefly)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if secret else 0o644)  # an overwritten file keeps its old mode otherwise


def make_team(
    out: Path,
    who: Sequence[Identity],
    cfg: CertConfig | None = None,
    *,
    force: bool = False,
    reuse_ca: bool = False,
) -> list[Path]:
    """Write the CA (or load it with ``reuse_ca``) and every robot's files under ``out``;
    returns the paths written. Refuses (CertError, nothing written) if any exists unless ``force``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    cfg = cfg or CertConfig()
    ca_pem, ca_key_path = out / "ca.pem", out / "ca.key"
    targets = [out / w.name / f for w in who for f in ("ca.pem", "robot.pem", "robot.key")]
    if not reuse_ca:
        targets = [ca_pem, ca_key_path, *targets]
    existing = [str(p) for p in targets if p.exists()]
    if existing and not force:
        raise CertError(f"refusing to overwrite {', '.join(existing)} (give --force to replace them)")
    now = dt.datetime.now(dt.UTC)
    if reuse_ca:
        try:
            ca_cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
            loaded = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        except (OSError, ValueError) as e:
            raise CertError(f"--reuse-ca: cannot read {ca_pem} and {ca_key_path}: {e}") from e
        if not isinstance(loaded, ec.EllipticCurvePrivateKey):
            raise CertError(f"--reuse-ca: {ca_key_path} is not an EC key made by pe-agent certs")
        ca_key = loaded
    else:
        ca_key, ca_cert = make_ca(cfg, now)
    ca_bytes = ca_cert.public_bytes(serialization.Encoding.PEM)
    written: list[Path] = []
    if not reuse_ca:
        _write(ca_key_path, _key_pem(ca_key), secret=True)
        _write(ca_pem, ca_bytes, secret=False)
        written += [ca_key_path, ca_pem]
    for w in who:
        key, cert = make_robot_cert(w, ca_key, ca_cert, cfg, now)
        folder = out / w.name
        _write(folder / "robot.key", _key_pem(key), secret=True)
        _write(folder / "robot.pem", cert.public_bytes(serialization.Encoding.PEM), secret=False)
        _write(folder / "ca.pem", ca_bytes, secret=False)
        written += [folder / "robot.key", folder / "robot.pem", folder / "ca.pem"]
    return written


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pe-agent certs",
        description=(
            "Make the team's CA and one TLS key + certificate per robot for Zenoh's mutual TLS "
            "(deploy/zenoh/peer-tls.json5). The names a peer dials (the host or IP of each "
            "tls/HOST:PORT endpoint) must be in the certificate: every name gets DNS names NAME and "
            "NAME.local; add its IP addresses with --hosts."
        ),
        epilog=(
            "Copy OUT/NAME/{ca.pem,robot.pem,robot.key} to /etc/pe-agent/tls/ on robot NAME "
            "(robot.key readable by the service user only); keep OUT/ca.key off the robots. "
            "Give the base station / router and the operator's laptop (for pe-agent stop) a name too."
        ),
    )
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write into")
    p.add_argument(
        "--robots",
        required=True,
        metavar="NAMES",
        help="comma-separated endpoint names, e.g. base,pursuer1,pursuer2,evader0,operator",
    )
    p.add_argument(
        "--hosts",
        default="",
        metavar="NAME=ADDR,...",
        help="more subject alternative names: NAME=IP or NAME=DNS (repeat a name for several)",
    )
    p.add_argument("--days", type=int, default=CertConfig().days, help="robot certificate validity (days)")
    p.add_argument("--ca-days", type=int, default=CertConfig().ca_days, help="CA validity (days)")
    p.add_argument("--reuse-ca", action="store_true", help="sign with OUT/ca.pem + OUT/ca.key already there")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        import cryptography  # noqa: F401
    except ImportError:
        print(f"pe-agent certs: error: {INSTALL_HINT}", file=sys.stderr)
        return 2
    try:
        if args.days < 1 or args.ca_days < 1:
            raise CertError("--days and --ca-days must be at least 1")
        who = identities(args.robots.split(","), [h for h in args.hosts.split(",") if h.strip()])
        written = make_team(
            args.out, who, CertConfig(ca_days=args.ca_days, days=args.days), force=args.force,
            reuse_ca=args.reuse_ca,
        )
    except (CertError, OSError) as e:
        print(f"pe-agent certs: error: {e}", file=sys.stderr)
        return 2
    for w in who:
        names = ", ".join([*w.dns, *w.ips])
        print(f"{w.name}: {args.out / w.name}/robot.pem  (SAN: {names})")
    ca_key = args.out / "ca.key"
    print(f"CA: {args.out / 'ca.pem'}  ({len(written)} files written; keep {ca_key} off the robots)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
