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

Each folder also gets ``zenoh.json5``: the TLS configuration of ``deploy/zenoh/peer-tls.json5``
(a router's for ``base``) with a short lease and the team's **access control list**
(:func:`team_acl`). Every Zenoh node checks what arrives on each link against the certificate
name of the node at the other end: a robot ``pursuer2`` may put, and declare liveliness, only
under its own keys (``pe/*/pursuer/2/**``, ``pe/*/sim/pursuer/2/cmd``, ``pe/*/alive/pursuer/2``),
pursuers and the referee (``world``) and the ``operator`` (the team-wide stop) also on
``pe/*/events``; ``base`` relays, so everything from it is accepted (the router enforces the
same list on what robots send it). Anyone of the CA may subscribe. A name the list does not know
may send nothing.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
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


# -- the team's access control list and Zenoh configs ---------------------------------------

RELAY = "base"  # the base station's router: relays every robot's messages, so all it sends passes
REFEREE = "world"  # the simulator's world process: sensor frames, its status, the referee's events
OPERATOR = "operator"  # pe-agent stop (and the simulation's launcher, which only watches)
_ROBOT = re.compile(r"^(pursuer|evader)([0-9]{1,6})$")
_SPEAK = ["put", "delete", "declare_queryable", "reply"]
_LISTEN = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"]
_ALL = [*_SPEAK, *_LISTEN, "liveliness_token"]
ZENOH_PORT = 7447
TLS_DIR = "/etc/pe-agent/tls"  # where deploy/zenoh/peer-tls.json5 expects a robot's files


def robot_name(role: str, number: int) -> str:
    """The certificate name of robot ``role``/``number`` (``pursuer1``), as ``pe-agent certs`` is given."""
    return f"{role}{number}"


def _speaks(name: str) -> tuple[list[str], list[str]]:
    """The keys ``name`` may put under, and the liveliness tokens it may declare."""
    m = _ROBOT.match(name)
    if m is not None:
        role, num = m.group(1), int(m.group(2))
        own = [f"pe/*/{role}/{num}/**", f"pe/*/sim/{role}/{num}/cmd"]
        return [*own, "pe/*/events"], [f"pe/*/alive/{role}/{num}"]
    if name == RELAY:
        return ["pe/**"], ["pe/**"]
    if name == REFEREE:
        return ["pe/*/events", "pe/*/sim/**"], []
    if name == OPERATOR:
        return ["pe/*/events"], []
    return [], []  # anyone else of the CA may listen only


def team_acl(names: Sequence[str]) -> dict[str, object]:
    """Zenoh's ``access_control`` for a team of certificate names (see the module docstring).

    Checked on what arrives (ingress) by each node, against the certificate name of the node
    at the other end of the link; what a node sends (egress) goes to any team name. Under
    ``default_permission: deny`` a name not in ``names`` (or a link without a certificate) can
    neither send nor receive."""
    rules: list[dict[str, object]] = [
        {"id": "listen", "permission": "allow", "flows": ["ingress"], "messages": _LISTEN,
         "key_exprs": ["pe/**"]},
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": _ALL, "key_exprs": ["**"]},
    ]
    subjects: list[dict[str, object]] = []
    policies: list[dict[str, object]] = []
    for name in names:
        puts, tokens = _speaks(name)
        mine = ["listen", "send"]
        if puts:
            rules.append({"id": f"{name} puts", "permission": "allow", "flows": ["ingress"],
                          "messages": _SPEAK, "key_exprs": puts})
            mine.append(f"{name} puts")
        if tokens:
            rules.append({"id": f"{name} alive", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": tokens})
            mine.append(f"{name} alive")
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "rules": mine, "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def zenoh_config(
    name: str,
    names: Sequence[str],
    tls_dir: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    lease_ms: int = 3000,
) -> dict[str, object]:
    """A whole Zenoh config for endpoint ``name`` of the team ``names``: mutual TLS with the files
    under ``tls_dir``, no multicast scouting, the team's lease and access control list; a
    router for :data:`RELAY`, a peer otherwise."""
    files = {"root_ca_certificate": "ca.pem", "listen_private_key": "robot.key",
             "listen_certificate": "robot.pem", "connect_private_key": "robot.key",
             "connect_certificate": "robot.pem"}
    tls: dict[str, object] = {k: f"{tls_dir.rstrip('/')}/{f}" for k, f in files.items()}
    tls["enable_mtls"] = True
    return {
        "mode": "router" if name == RELAY else "peer",
        "connect": {"endpoints": list(connect)},
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms, "keep_alive": 4}, "tls": tls}},
        "access_control": team_acl(names),
    }


def _field_config(who: Identity, team: Sequence[Identity], tls_dir: str) -> dict[str, object]:
    """The config ``pe-agent certs`` writes for ``who``: listening on every interface, dialling
    the base station (by its first --hosts address, else base.local) or, without one, every
    teammate that has a --hosts address."""
    def dial(w: Identity) -> str:
        host = w.ips[0] if w.ips else (w.dns[2] if len(w.dns) > 2 else w.dns[1])
        return f"tls/{host}:{ZENOH_PORT}"

    base = [w for w in team if w.name == RELAY]
    if who.name == RELAY:
        seeds: list[str] = []
    elif base:
        seeds = [dial(base[0])]
    else:
        seeds = [dial(w) for w in team if w.name != who.name and (w.ips or len(w.dns) > 2)]
    listen = [f"tls/0.0.0.0:{ZENOH_PORT}"] if who.name == RELAY or _ROBOT.match(who.name) else []
    return zenoh_config(who.name, [w.name for w in team], tls_dir, listen=listen, connect=seeds)


def write_configs(out: Path, who: Sequence[Identity], tls_dir: str = TLS_DIR) -> list[Path]:
    """``OUT/NAME/zenoh.json5`` for every name of ``who`` (the whole team: the ACL names them all)."""
    written = []
    for w in who:
        path = out / w.name / "zenoh.json5"
        head = (f"// Zenoh config of {w.name}, written by pe-agent certs for the team "
                f"{', '.join(x.name for x in who)}: mutual TLS and the team's access control list.\n"
                f"// Check its endpoints; run with --zenoh-config {tls_dir.rstrip('/')}/zenoh.json5\n")
        text = head + json.dumps(_field_config(w, who, tls_dir), indent=2) + "\n"
        _write(path, text.encode(), secret=False)
        written.append(path)
    return written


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
    configs: bool = True,
) -> list[Path]:
    """Write the CA (or load it with ``reuse_ca``) and every robot's files under ``out``;
    returns the paths written. Refuses (CertError, nothing written) if any exists unless ``force``.
    Every team folder's ``zenoh.json5`` is (re)written (unless not ``configs``): its access
    control list names the team."""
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
    if not configs:
        return written
    # the access control list names the whole team: robots signed before with this CA too
    team = [*who, *(_identity_of(f) for f in sorted(out.iterdir()) if f.is_dir() and f.name not in
                    {w.name for w in who} and (f / "robot.pem").is_file())]
    return written + write_configs(out, team)


def _identity_of(folder: Path) -> Identity:
    """The subject of a certificate made before (``folder/robot.pem``), for the team's ACL."""
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((folder / "robot.pem").read_bytes())
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return Identity(folder.name, (folder.name, f"{folder.name}.local"), ())
    dns = tuple(san.get_values_for_type(x509.DNSName))
    ips = tuple(str(i) for i in san.get_values_for_type(x509.IPAddress))
    return Identity(folder.name, dns, ips)


def sim_tls(folder: Path, robots: Sequence[str]) -> dict[str, Path]:
    """Throw-away certificates for a simulated game on loopback (``pe-agent --sim --tls``): the
    referee, the launcher (as the operator) and every robot get a certificate for 127.0.0.1 and
    a Zenoh config (mutual TLS and the team's access control list, endpoints left to the
    command line) in ``folder`` (keep it private: it holds the keys). Returns name -> config."""
    names = [REFEREE, OPERATOR, *robots]
    make_team(folder, identities(names, [f"{n}=127.0.0.1" for n in names]), configs=False)
    out = {}
    for n in names:
        out[n] = folder / n / "zenoh.json5"
        _write(out[n], json.dumps(zenoh_config(n, names, str(folder / n)), indent=2).encode(), secret=False)
    return out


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
            "Copy OUT/NAME/{ca.pem,robot.pem,robot.key,zenoh.json5} to /etc/pe-agent/tls/ on robot NAME "
            "(robot.key readable by the service user only) and run it with --zenoh-config "
            "/etc/pe-agent/tls/zenoh.json5; keep OUT/ca.key off the robots. "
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
    configs = sorted(str(f.parent.name) for f in written if f.name == "zenoh.json5")
    print(f"Zenoh configs (mutual TLS + the team's access control list for {', '.join(configs)}): "
          f"{args.out}/NAME/zenoh.json5")
    ca_key = args.out / "ca.key"
    print(f"CA: {args.out / 'ca.pem'}  ({len(written)} files written; keep {ca_key} off the robots)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
