"""``zflock secure init DIR --robots N``: everything a secured deployment needs, in DIR.

- ``ca.pem`` / ``ca.key``: a fresh certificate authority (EC P-256, 10 years);
- ``router.pem`` / ``router.key``: the router's TLS certificate for 127.0.0.1 / localhost (and
  ``--host`` names), signed by the CA;
- ``users.txt``: one ``user:password`` line per node (random passwords) — the router's
  ``transport.auth.usrpwd`` dictionary; keep DIR private (mode 0700, files 0600);
- ``<node>.json5`` per node (``robot0`` .. ``robotN-1``, ``world``, ``recorder``, ``launcher``):
  its Zenoh client configuration: its user and password, and the CA to check the router with;
- ``router.json5``: the router's configuration: TLS, user/password authentication and an
  ``access_control`` profile with default deny, under which robot I may put only its own state,
  command and health keys and its liveliness token, and subscribe only to state cells, its
  own odometry and agents and the world's status; the world only its keys; the recorder only
  subscribes; the launcher only follows the world's status.

Nodes use it with ``--secure DIR`` (``zflock.zenoh_cli``): the secured settings of the node's
``<name>.json5`` are laid over its base configuration (``-c``), and endpoints are ``tls/...``.
Clients check the router's certificate against the host name they connect to: ``zflock run``
uses 127.0.0.1; the compose demo (``zflock compose --secure DIR``) connects to ``router``, so
make its deployment with ``--host router``.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from zflock.errors import ZflockError

ALL = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
       "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
DECLARES = ["declare_subscriber", "declare_queryable", "liveliness_token", "declare_liveliness_subscriber"]


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def make_certificates(out: Path, hosts: list[str]) -> None:
    """CA and router certificate (with ``hosts`` as subject alternative names) into ``out``."""
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder().subject_name(_name("zflock CA")).issuer_name(_name("zflock CA"))
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=3650))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    cert = (
        x509.CertificateBuilder().subject_name(_name("localhost")).issuer_name(ca.subject)
        .public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=3650))
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    _write(out / "ca.key", _key_pem(ca_key))
    _write(out / "router.pem", cert.public_bytes(serialization.Encoding.PEM))
    _write(out / "router.key", _key_pem(key))


def certificate_hosts(pem: Path) -> list[str]:
    """The host names and addresses a certificate is valid for (its subject alternative names)."""
    try:
        cert = x509.load_pem_x509_certificate(pem.read_bytes())
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (OSError, ValueError, x509.ExtensionNotFound) as exc:
        raise ZflockError(f"{pem}: not a certificate with host names: {exc}") from None
    return [*sans.get_values_for_type(x509.DNSName), *(str(a) for a in sans.get_values_for_type(x509.IPAddress))]


def _write(path: Path, data: bytes | str) -> None:
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    os.chmod(path, 0o600)


def _rule(rid: str, messages: list[str], flow: str, key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": key_exprs}


def profile(user: str) -> list[dict]:
    """The allow rules of one node (router's view: ingress = what it sends, egress = what it gets)."""
    z = "zflock/*"
    if user.startswith("robot"):
        i = user.removeprefix("robot")
        mine = [f"{z}/state/*/*/{i}", f"{z}/robot/{i}/cmd", f"{z}/health/{user}"]
        hears = [f"{z}/state/**", f"{z}/robot/{i}/odom", f"{z}/robot/{i}/beta", f"{z}/world/status"]
        return [
            _rule(f"{user}-put", ["put"], "ingress", mine),
            _rule(f"{user}-token", ["liveliness_token"], "ingress", [f"{z}/alive/robot/{i}"]),
            _rule(f"{user}-sub", ["declare_subscriber"], "ingress", hears),
            _rule(f"{user}-ask", ["query", "declare_liveliness_subscriber", "liveliness_query"], "ingress", [f"{z}/world/scenario", f"{z}/alive/world"]),
            _rule(f"{user}-get", ["put"], "egress", hears),
            _rule(f"{user}-answers", ["reply", "liveliness_token"], "egress", [f"{z}/world/scenario", f"{z}/alive/world"]),
            _rule(f"{user}-routing", DECLARES, "egress", ["zflock/**"]),  # who subscribes where: routing metadata only
        ]
    if user == "world":
        puts = [f"{z}/robot/*/odom", f"{z}/robot/*/beta", f"{z}/world/graph", f"{z}/world/status", f"{z}/health/world"]
        return [
            _rule("world-put", ["put"], "ingress", puts),
            _rule("world-serve", ["declare_queryable", "reply"], "ingress", [f"{z}/world/scenario"]),
            _rule("world-token", ["liveliness_token"], "ingress", [f"{z}/alive/world"]),
            _rule("world-sub", ["declare_subscriber", "declare_liveliness_subscriber"], "ingress", [f"{z}/robot/*/cmd", f"{z}/alive/**"]),
            _rule("world-get", ["put", "query", "liveliness_token"], "egress", [f"{z}/robot/*/cmd", f"{z}/world/scenario", f"{z}/alive/**"]),
            _rule("world-routing", DECLARES, "egress", ["zflock/**"]),
        ]
    if user == "recorder":
        return [
            _rule("recorder-sub", ["declare_subscriber", "query", "declare_liveliness_subscriber"], "ingress", ["zflock/**"]),
            _rule("recorder-token", ["liveliness_token"], "ingress", [f"{z}/alive/recorder"]),
            _rule("recorder-get", ["put", "reply", "liveliness_token"], "egress", ["zflock/**"]),
            _rule("recorder-routing", DECLARES, "egress", ["zflock/**"]),
        ]
    if user == "launcher":
        return [
            _rule("launcher-sub", ["declare_subscriber"], "ingress", [f"{z}/world/status"]),
            _rule("launcher-get", ["put"], "egress", [f"{z}/world/status"]),
            _rule("launcher-routing", DECLARES, "egress", ["zflock/**"]),
        ]
    raise ZflockError(f"no access profile for {user!r}")


def router_config(out: Path, users: list[str]) -> dict:
    rules, subjects, policies = [], [], []
    for u in users:
        r = profile(u)
        rules += r
        subjects.append({"id": f"{u}-subject", "usernames": [u]})
        policies.append({"id": f"{u}-policy", "rules": [x["id"] for x in r], "subjects": [f"{u}-subject"]})
    return {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"listen_private_key": str(out / "router.key"), "listen_certificate": str(out / "router.pem")}},
            "auth": {"usrpwd": {"dictionary_file": str(out / "users.txt")}},
        },
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies},
    }


def client_config(out: Path, user: str, password: str) -> dict:
    return {
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"tls": {"root_ca_certificate": str(out / "ca.pem")}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }


def init(out: Path, robots: int, hosts: list[str]) -> list[str]:
    """Write a secured deployment for ``robots`` robots into ``out``; returns the node names."""
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    make_certificates(out, ["127.0.0.1", "localhost", *hosts])
    users = [f"robot{i}" for i in range(robots)] + ["world", "recorder", "launcher"]
    passwords = {u: secrets.token_urlsafe(18) for u in users}
    _write(out / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    for u in users:
        _write(out / f"{u}.json5", json.dumps(client_config(out, u, passwords[u]), indent=1))
    _write(out / "router.json5", json.dumps(router_config(out, users), indent=1))
    return users


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["init"], help="init: make the CA, certificates, credentials and configurations")
    p.add_argument("dir", type=Path, metavar="DIR", help="where (made private: mode 0700)")
    p.add_argument("--robots", type=int, default=15, metavar="N", help="one credential per robot 0..N-1 (default 15)")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="another name or address the router's certificate is valid for, beside 127.0.0.1 and localhost "
                        "(repeatable; `--host router` for `zflock compose --secure`)")


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.robots <= 100_000:
        raise ZflockError(f"--robots {args.robots}: must be in 1..100000")
    users = init(args.dir, args.robots, args.host)
    print(f"zflock secure: {len(users)} credentials, CA and router configuration in {args.dir.resolve()}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="zflock secure", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
