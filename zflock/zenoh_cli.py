"""What every zflock process shares: the standard Zenoh flags, and the plumbing of a node.

Flags (zenoh-python's examples' ``-m/-e/-l/-c`` set): ``add_zenoh_arguments`` adds them,
``zenoh_config`` builds a ``zenoh.Config`` from them. The base configuration is the ``-c`` file,
else the file named by ``ZENOH_CONFIG``, else Zenoh's defaults; flags override it.

Multicast scouting is **off** unless asked for: Zenoh's own default scouts on every network
interface, which a flock on one machine (or on a test loopback) must not do. ``--multicast-scouting``
turns it on, so does a configuration file that sets ``scouting/multicast/enabled`` itself;
``--no-multicast-scouting`` is accepted as in the Zenoh tools and wins over a file.

``--secure DIR`` (a deployment made by ``zflock secure init``) lays the node's secured settings
over that base: TLS (``transport/link/tls``), user/password (``transport/auth/usrpwd``), the
router's ``access_control`` and any endpoints of DIR/<node>.json5, so a node keeps its own
settings (the compose demo's connect retries) and gains its credentials; then every ``tcp/``
endpoint becomes ``tls/``. A file those settings name (certificate, key, password dictionary)
is relative to DIR, and one that is not where it is named is taken from DIR by its file name:
a deployment folder can move, or be mounted into a container at another path (``zflock compose
--secure``).

The plumbing every node process shares (signals, drops, wake-ups, the run's skeleton) is in
``zflock.nodes.runner``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import zenoh

from zflock.errors import ZflockError

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
MODES = ("client", "peer", "router")


class ZenohConfigError(ZflockError):
    """A Zenoh configuration file or flag value was refused, or no session could be opened with it."""


def add_zenoh_arguments(
    parser: argparse.ArgumentParser,
    *,
    mode: str = "client",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    modes: tuple[str, ...] = ("client", "peer"),
) -> None:
    """The standard Zenoh flags; ``mode``/``connect``/``listen`` are this program's defaults."""
    g = parser.add_argument_group("zenoh", "session settings (flags override -c FILE or $ZENOH_CONFIG)")
    g.add_argument("-m", "--mode", choices=modes, default=mode, help=f"session mode (default {mode})")
    g.add_argument(
        "-e", "--connect", metavar="ENDPOINT", action="append",
        help=f"endpoint to connect to, repeatable (default {', '.join(connect) if connect else 'none'})",
    )
    g.add_argument(
        "-l", "--listen", metavar="ENDPOINT", action="append",
        help=f"endpoint to listen on, repeatable (default {', '.join(listen) if listen else 'none'})",
    )
    g.add_argument("-c", "--config", metavar="FILE", help="Zenoh JSON5 configuration file")
    g.add_argument(
        "--secure", metavar="DIR", type=Path,
        help="a secured deployment (`zflock secure init DIR`): this node's TLS, credentials and access control laid over the base; tcp/ endpoints become tls/",
    )
    ms = g.add_mutually_exclusive_group()
    ms.add_argument(
        "--multicast-scouting", dest="multicast_scouting", action="store_const", const=True, default=None,
        help="enable multicast scouting (off by default in zflock)",
    )
    ms.add_argument(
        "--no-multicast-scouting", dest="multicast_scouting", action="store_const", const=False,
        help="disable multicast scouting (zflock's default; accepted as in the Zenoh tools)",
    )
    parser.set_defaults(zenoh_default_connect=connect or [], zenoh_default_listen=listen or [])


def zenoh_config(args: argparse.Namespace, user: str | None = None) -> zenoh.Config:
    """The session configuration from the flags of ``add_zenoh_arguments`` (see the module doc).

    With ``--secure DIR`` the secured settings of DIR/<user>.json5 (DIR/router.json5 in router
    mode) are laid over the base, and its endpoints use TLS.
    """
    secure: Path | None = getattr(args, "secure", None)
    try:
        if args.config:
            conf = zenoh.Config.from_file(args.config)
        elif os.environ.get(zenoh.Config.DEFAULT_CONFIG_PATH_ENV):
            conf = zenoh.Config.from_env()
        else:
            conf = zenoh.Config()
    except zenoh.ZError as exc:
        src = args.config or f"${zenoh.Config.DEFAULT_CONFIG_PATH_ENV}={os.environ.get(zenoh.Config.DEFAULT_CONFIG_PATH_ENV)}"
        raise ZenohConfigError(f"Zenoh configuration {src}: {exc}") from None
    if secure is not None:
        for key, value in secure_settings(secure, "router" if args.mode == "router" else user).items():
            _insert(conf, key, value)
    _insert(conf, "mode", args.mode)
    connect = args.connect or args.zenoh_default_connect
    listen = args.listen or args.zenoh_default_listen
    if connect:
        _insert(conf, "connect/endpoints", connect)
    if listen:
        _insert(conf, "listen/endpoints", listen)
    if secure is not None:  # a secured deployment speaks TLS only, whichever source named the endpoint
        for key in ("connect/endpoints", "listen/endpoints"):
            was = json.loads(conf.get_json(key))
            if (now := _tls(was)) != was:
                _insert(conf, key, now)
    multicast = args.multicast_scouting
    if multicast is None:
        # Off unless the configuration file itself turned it on.
        multicast = json.loads(conf.get_json("scouting/multicast/enabled")) is True
    _insert(conf, "scouting/multicast/enabled", multicast)
    return conf


SECURED = ("transport/link/tls", "transport/auth/usrpwd")  # laid over the base setting by setting
FILE_SETTINGS = frozenset({"root_ca_certificate", "listen_private_key", "listen_certificate", "connect_private_key",
                           "connect_certificate", "dictionary_file"})


def secure_settings(secure: Path, name: str | None) -> dict[str, Any]:
    """The secured settings of ``secure``/<name>.json5, key path -> value, its files found in ``secure``.

    Every non-null setting under ``SECURED``, the whole ``access_control`` if it is enabled, and
    endpoints the file sets; Zenoh parses the file (JSON5), so its defaults (null) are "not set".
    """
    path = secure / f"{name}.json5"
    if name is None or not path.is_file():
        raise ZenohConfigError(f"--secure {secure}: no credentials {path} for {name!r} (made by `zflock secure init`)")
    try:
        sec = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"--secure {secure}: {path}: {exc}") from None
    out: dict[str, Any] = {}
    for section in SECURED:
        for key, value in json.loads(sec.get_json(section)).items():
            if value is not None:
                out[f"{section}/{key}"] = str(secure_file(secure, value)) if key in FILE_SETTINGS else value
    acl = json.loads(sec.get_json("access_control"))
    if acl.get("enabled"):
        out["access_control"] = acl
    default = zenoh.Config()
    for key in ("connect/endpoints", "listen/endpoints"):
        if (value := json.loads(sec.get_json(key))) != json.loads(default.get_json(key)):
            out[key] = value
    return out


def secure_file(secure: Path, named: str) -> Path:
    """Where a file a secured configuration names is: relative to DIR, or in DIR by name if moved."""
    p = Path(named)
    if not p.is_absolute():
        return secure / p
    if not p.exists() and (secure / p.name).exists():
        return secure / p.name
    return p


def _tls(endpoints: Any) -> Any:
    """``endpoints`` (a list, or Zenoh's per-mode dict of lists) with ``tcp/`` made ``tls/``."""
    if isinstance(endpoints, dict):
        return {mode: _tls(v) for mode, v in endpoints.items()}
    if isinstance(endpoints, list):
        return ["tls/" + e.removeprefix("tcp/") if isinstance(e, str) and e.startswith("tcp/") else e for e in endpoints]
    return endpoints


def beyond_loopback(endpoints: list[str]) -> list[str]:
    """The endpoints (``tcp/HOST:PORT`` ...) that listen on more than this machine's loopback."""
    out = []
    for ep in endpoints:
        host = ep.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]").split("#")[0]
        if not (host.startswith("127.") or host in ("::1", "localhost")):
            out.append(ep)
    return out


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open`` with a clear error (e.g. a client whose router is not up yet).

    Zenoh's own warnings (a link closed for congestion, a lease expired) go to the node's log;
    RUST_LOG overrides the level.
    """
    zenoh.init_log_from_env_or("warn")
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"cannot open a Zenoh session (connect {conf.get_json('connect/endpoints')}): {exc}") from None


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"Zenoh configuration {key} = {value!r}: {exc}") from None
