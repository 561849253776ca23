"""The bus's certificates: a CA, the router's certificate, one client certificate per identity.

``mobigrasp security init`` makes them with the ``cryptography`` package (ECDSA P-256, X.509;
nothing here is home-made crypto), ``mobigrasp security check`` reports what is wrong with them,
``mobigrasp security export IDENTITY --out DIR`` copies one identity (and the CA's certificate,
never its key) for another machine: the GPU box. zenoh does the TLS: mutual, so a client without a
certificate from this CA gets no session, and the router's ACL (``common/bus/access.py``) matches
each client by its certificate's common name, which is its identity.

Layout of a security folder (default ``run/security/<robot>/``, outside git)::

    ca.pem  ca.key                        the CA (its key only on the machine that runs init)
    identities/<identity>/cert.pem key.pem   one per identity, ``router`` for the router and
                                          ``console-web`` for the console's https
    zenoh/<identity>.json5  zenoh/router.json5   zenoh configs for other tools (zenoh CLI, zenohd)
    security.json                         robot, router names and addresses, when made
    processes/<identity>/                 what the supervisor hands each child: that identity only

Private keys are written mode 0600 in folders of mode 0700.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from common.bus import access
from common.errors import ConfigError

ROUTER = "router"
"""The router's certificate (a server certificate for the robot's names and addresses)."""
CONSOLE_WEB = "console-web"
"""A server certificate for the console's https (its ``tls_cert``/``tls_key``), for the same names;
a browser that trusts ``ca.pem`` trusts it."""
SERVERS = (ROUTER, CONSOLE_WEB)
DEFAULT_PORT = 7447
CA_DAYS = 3650
LEAF_DAYS = 730
EXPIRY_WARNING_DAYS = 30
LOOPBACK_NAMES = ("localhost", "127.0.0.1")


def default_dir(robot: str) -> Path:
    return Path(os.environ.get("MOBIGRASP_RUN_DIR", "run")) / "security" / robot


def cert_path(folder: Path, identity: str) -> Path:
    return folder / "identities" / identity / "cert.pem"


def key_path(folder: Path, identity: str) -> Path:
    return folder / "identities" / identity / "key.pem"


def ca_path(folder: Path) -> Path:
    return folder / "ca.pem"


# ------------------------------------------------------------------------------------------ zenoh
def client_tls(folder: Path, identity: str) -> dict:
    """The ``transport/link/tls`` block of a client: the CA to trust, its own certificate (mTLS)."""
    folder = folder.resolve()
    return {"root_ca_certificate": str(ca_path(folder)), "enable_mtls": True, "verify_name_on_connect": True,
            "connect_private_key": str(key_path(folder, identity)), "connect_certificate": str(cert_path(folder, identity))}


def router_tls(folder: Path) -> dict:
    """The router's ``transport/link/tls`` block: its certificate, and client certificates required."""
    folder = folder.resolve()
    return {"root_ca_certificate": str(ca_path(folder)), "enable_mtls": True,
            "listen_private_key": str(key_path(folder, ROUTER)), "listen_certificate": str(cert_path(folder, ROUTER))}


def client_config(folder: Path, identity: str, connect: str) -> dict:
    return {"mode": "client", "connect": {"endpoints": [connect]}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": client_tls(folder, identity)}}}


def router_config(folder: Path, robot: str, listen: list[str]) -> dict:
    return {"mode": "router", "listen": {"endpoints": listen}, "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": router_tls(folder)}}, "access_control": access.router_acl(robot)}


# ------------------------------------------------------------------------------------------ init
@dataclass(frozen=True)
class Manifest:
    robot: str
    hosts: tuple[str, ...]
    port: int
    created: str

    @classmethod
    def read(cls, folder: Path) -> "Manifest":
        path = folder / "security.json"
        try:
            data = json.loads(path.read_text())
            return cls(robot=data["robot"], hosts=tuple(data["hosts"]), port=int(data["port"]), created=data["created"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not a security folder's manifest ({exc}); run mobigrasp security init") from exc


def _write(path: Path, data: bytes, mode: int) -> None:
    """Whole or not at all: a process that reads the file while it is rewritten (a re-export
    while a service reconnects) gets the old one or the new one, never half a key."""
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    fd = os.open(part, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(part, mode)
    os.replace(part, path)


def _write_private(path: Path, data: bytes) -> None:
    _write(path, data, 0o600)
    os.chmod(path.parent, 0o700)


def _write_public(path: Path, data: bytes) -> None:
    _write(path, data, 0o644)


def init(folder: Path, robot: str, hosts: tuple[str, ...] = (), port: int = DEFAULT_PORT, *, force: bool = False,
         ca_days: int = CA_DAYS, leaf_days: int = LEAF_DAYS) -> Manifest:
    """Make the CA, the router's certificate (for ``localhost``, ``127.0.0.1`` and ``hosts``) and
    one client certificate per identity of the access table, and write the zenoh configs."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if (folder / "security.json").exists() and not force:
        raise ConfigError(f"{folder} has certificates already (mobigrasp security check); --force replaces them")
    names = tuple(dict.fromkeys((*LOOPBACK_NAMES, *hosts)))
    now = dt.datetime.now(dt.timezone.utc)

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    def pem(cert) -> bytes:
        return cert.public_bytes(serialization.Encoding.PEM)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "mobigrasp"),
                         x509.NameAttribute(NameOID.COMMON_NAME, f"mobigrasp CA {robot}")])
    usage = dict(content_commitment=False, key_encipherment=False, data_encipherment=False, key_agreement=False,
                 encipher_only=False, decipher_only=False)
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
          .not_valid_after(now + dt.timedelta(days=ca_days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, **usage), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write_private(folder / "ca.key", pem_key(ca_key))
    _write_public(ca_path(folder), pem(ca))

    def leaf(identity: str, server: bool) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (x509.CertificateBuilder()
                   .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "mobigrasp"),
                                            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, robot),
                                            x509.NameAttribute(NameOID.COMMON_NAME, identity)]))
                   .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=leaf_days))
                   .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                   .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False, **usage), critical=True)
                   .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]),
                                  critical=False)
                   .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
        if server:
            sans: list[x509.GeneralName] = []
            for name in names:
                try:
                    sans.append(x509.IPAddress(ipaddress.ip_address(name)))
                except ValueError:
                    sans.append(x509.DNSName(name))
            builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
        cert = builder.sign(ca_key, hashes.SHA256())
        _write_private(key_path(folder, identity), pem_key(key))
        _write_public(cert_path(folder, identity), pem(cert))

    for server in SERVERS:
        leaf(server, server=True)
    for identity in access.IDENTITIES:
        leaf(identity, server=False)
    manifest = Manifest(robot=robot, hosts=names, port=port, created=now.isoformat(timespec="seconds"))
    write_configs(folder, manifest)
    _write_public(folder / "security.json", json.dumps(manifest.__dict__, indent=2).encode())
    os.chmod(folder, 0o700)
    return manifest


def write_configs(folder: Path, manifest: Manifest) -> list[Path]:
    """The zenoh JSON5 configs, for tools that are not mobigrasp's (the zenoh CLI, a zenohd)."""
    out = []
    listen = [f"tls/{h if ':' not in h else '[' + h + ']'}:{manifest.port}" for h in manifest.hosts if h != "localhost"]
    path = folder / "zenoh" / "router.json5"
    _write_public(path, json.dumps(router_config(folder, manifest.robot, listen), indent=1).encode())
    out.append(path)
    for identity in access.IDENTITIES:
        if (folder / "identities" / identity).is_dir():
            path = folder / "zenoh" / f"{identity}.json5"
            _write_public(path, json.dumps(client_config(folder, identity, f"tls/127.0.0.1:{manifest.port}"), indent=1).encode())
            out.append(path)
    return out


def export(folder: Path, identity: str, out: Path) -> Path:
    """A security folder holding only ``identity`` (and the CA's certificate, never its key): for
    the GPU box, and for each process the supervisor starts (:func:`process_dir`). ``identity`` may
    also be ``router``: a router on a machine of its own."""
    if identity not in (*access.IDENTITIES, ROUTER):
        raise ConfigError(f"no identity {identity!r}; known: {', '.join((*access.IDENTITIES, ROUTER))}")
    manifest = Manifest.read(folder)
    if not cert_path(folder, identity).is_file():
        raise ConfigError(f"{folder} has no certificate for {identity!r}")
    _write_public(ca_path(out), ca_path(folder).read_bytes())
    _write_public(cert_path(out, identity), cert_path(folder, identity).read_bytes())
    _write_private(key_path(out, identity), key_path(folder, identity).read_bytes())
    _write_public(out / "security.json", (folder / "security.json").read_bytes())
    write_configs(out, manifest)
    os.chmod(out, 0o700)
    return out


PROCESSES = "processes"
"""The sub-folder of a security folder where the supervisor puts each child's own folder."""


def process_dir(folder: Path, identity: str) -> Path:
    """The folder a supervised process gets: ``folder/processes/<identity>``, exported from
    ``folder`` when the supervisor starts (a renewed certificate takes effect at its next start),
    holding that identity's certificate and key and the CA's certificate only. A process cannot
    present another identity's certificate, nor sign one."""
    out = folder / PROCESSES / identity
    (folder / PROCESSES).mkdir(mode=0o700, exist_ok=True)
    return export(folder, identity, out)


# ------------------------------------------------------------------------------------------ check
@dataclass(frozen=True)
class Finding:
    level: str  # "ok" | "warn" | "error"
    what: str
    detail: str


def check(folder: Path, robot: str | None = None, now: dt.datetime | None = None) -> list[Finding]:
    """What is wrong with a security folder: missing or expired certificates, certificates not
    signed by its CA or naming another identity, keys that do not match or that others can read,
    configs that no longer match the certificates or the access table."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    now = now or dt.datetime.now(dt.timezone.utc)
    found: list[Finding] = []
    try:
        manifest = Manifest.read(folder)
    except ConfigError as exc:
        return [Finding("error", "security.json", str(exc))]
    if robot is not None and robot != manifest.robot:
        found.append(Finding("error", "security.json", f"made for robot {manifest.robot!r}, not {robot!r}"))
    try:
        ca = x509.load_pem_x509_certificate(ca_path(folder).read_bytes())
    except (OSError, ValueError) as exc:
        return [*found, Finding("error", "ca.pem", f"unreadable: {exc}")]

    def expiry(what: str, cert) -> None:
        left = cert.not_valid_after_utc - now
        if left.total_seconds() <= 0:
            found.append(Finding("error", what, f"expired on {cert.not_valid_after_utc:%Y-%m-%d}"))
        elif left.days < EXPIRY_WARNING_DAYS:
            found.append(Finding("warn", what, f"expires in {left.days} days ({cert.not_valid_after_utc:%Y-%m-%d}); renew with init --force"))
        else:
            found.append(Finding("ok", what, f"valid until {cert.not_valid_after_utc:%Y-%m-%d}"))

    expiry("ca.pem", ca)
    ca_key_file = folder / "ca.key"
    if ca_key_file.exists() and ca_key_file.stat().st_mode & 0o077:
        found.append(Finding("error", "ca.key", f"mode {ca_key_file.stat().st_mode & 0o777:o}: others can read the CA's key (chmod 600)"))
    present = [i for i in (*SERVERS, *access.IDENTITIES) if (folder / "identities" / i).is_dir()]
    if not present:
        found.append(Finding("error", "identities", "none"))
    for identity in present:
        what = f"identities/{identity}"
        try:
            cert = x509.load_pem_x509_certificate(cert_path(folder, identity).read_bytes())
            key = serialization.load_pem_private_key(key_path(folder, identity).read_bytes(), password=None)
        except (OSError, ValueError) as exc:
            found.append(Finding("error", what, f"unreadable: {exc}"))
            continue
        try:
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, Exception) as exc:  # InvalidSignature, or another issuer
            found.append(Finding("error", what, f"not signed by this folder's CA ({type(exc).__name__})"))
        cn = [a.value for a in cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)]
        if cn != [identity]:
            found.append(Finding("error", what, f"certificate names {cn}, not {identity!r}"))
        public = cert.public_key()
        if not isinstance(key, ec.EllipticCurvePrivateKey) or not isinstance(public, ec.EllipticCurvePublicKey) \
                or key.public_key().public_numbers() != public.public_numbers():
            found.append(Finding("error", what, "key.pem does not match cert.pem"))
        mode = key_path(folder, identity).stat().st_mode & 0o777
        if mode & 0o077:
            found.append(Finding("error", what, f"key.pem mode {mode:o}: others can read it (chmod 600)"))
        if identity in SERVERS:
            try:
                sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
                names = {str(n) for n in sans.get_values_for_type(x509.DNSName)} | {str(n) for n in sans.get_values_for_type(x509.IPAddress)}
            except x509.ExtensionNotFound:
                names = set()
            missing = set(manifest.hosts) - names
            if missing:
                found.append(Finding("error", what, f"does not name {sorted(missing)} of security.json's hosts"))
        expiry(what, cert)
    router_file = folder / "zenoh" / "router.json5"
    if router_file.exists():
        try:
            text = json.loads(router_file.read_text())
        except ValueError as exc:
            found.append(Finding("error", "zenoh/router.json5", f"unreadable: {exc}"))
        else:
            if text.get("access_control") != access.router_acl(manifest.robot):
                found.append(Finding("warn", "zenoh/router.json5", "its ACL is not the access table's any more (the router "
                                     "generates its own at start; init --force or export rewrites the file)"))
            if text.get("transport", {}).get("link", {}).get("tls") != router_tls(folder):
                found.append(Finding("error", "zenoh/router.json5", "names other certificate files than this folder's (or the "
                                     "folder was moved: export or init --force rewrites the file)"))
    for identity in present:
        config_file = folder / "zenoh" / f"{identity}.json5"
        if identity in SERVERS or not config_file.exists():
            continue
        try:
            tls = json.loads(config_file.read_text()).get("transport", {}).get("link", {}).get("tls")
        except (ValueError, AttributeError) as exc:
            found.append(Finding("error", f"zenoh/{identity}.json5", f"unreadable: {exc}"))
            continue
        if tls != client_tls(folder, identity):
            found.append(Finding("error", f"zenoh/{identity}.json5", f"does not present this folder's identities/{identity}/ "
                                 "certificate with its CA (another identity's, or the folder was moved: export or init --force "
                                 "rewrites the file)"))
    return found


# ------------------------------------------------------------------------------------------ CLI
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mobigrasp security", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="action", required=True)
    robot_default = os.environ.get("MOBIGRASP_ROBOT", "mg1")
    p_init = sub.add_parser("init", help="make the CA and every certificate")
    p_init.add_argument("--robot", default=robot_default)
    p_init.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                        help="a name or address the GPU box reaches the robot's router at (repeatable)")
    p_init.add_argument("--port", type=int, default=DEFAULT_PORT, help="the router's TLS port in the generated configs")
    p_init.add_argument("--out", type=Path, help="folder (default run/security/<robot>)")
    p_init.add_argument("--force", action="store_true", help="replace existing certificates")
    p_check = sub.add_parser("check", help="expiry, permissions, mismatches")
    p_check.add_argument("--robot", default=robot_default)
    p_check.add_argument("--dir", type=Path, help="folder (default run/security/<robot>)")
    p_check.add_argument("--json", action="store_true")
    p_export = sub.add_parser("export", help="one identity's certificate, key and the CA certificate, for another machine")
    p_export.add_argument("identity", choices=(*access.IDENTITIES, ROUTER))
    p_export.add_argument("--robot", default=robot_default)
    p_export.add_argument("--dir", type=Path, help="folder (default run/security/<robot>)")
    p_export.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        if args.action == "init":
            folder = args.out or default_dir(args.robot)
            manifest = init(folder, args.robot, tuple(args.host), args.port, force=args.force)
            print(json.dumps({"dir": str(folder), "robot": manifest.robot, "router_names": list(manifest.hosts),
                              "identities": list(access.IDENTITIES)}))
            return 0
        if args.action == "export":
            out = export(args.dir or default_dir(args.robot), args.identity, args.out)
            print(json.dumps({"dir": str(out), "identity": args.identity}))
            return 0
        findings = check(args.dir or default_dir(args.robot), args.robot)
    except ConfigError as exc:
        print(f"mobigrasp security {args.action}: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps([f.__dict__ for f in findings]))
    else:
        for f in findings:
            print(f"{f.level:5}  {f.what:28} {f.detail}")
    return 1 if any(f.level == "error" for f in findings) else 0
