"""What every zflock process shares: the standard Zenoh flags, and the plumbing of a node.

Flags (zenoh-python's examples' ``-m/-e/-l/-c`` set): ``add_zenoh_arguments`` adds them,
``zenoh_config`` builds a ``zenoh.Config`` from them. The base configuration is the ``-c`` file,
else the file named by ``ZENOH_CONFIG``, else Zenoh's defaults; flags override it.

Multicast scouting is **off** unless asked for: Zenoh's own default scouts on every network
interface, which a flock on one machine (or on a test loopback) must not do. ``--multicast-scouting``
turns it on, so does a configuration file that sets ``scouting/multicast/enabled`` itself;
``--no-multicast-scouting`` is accepted as in the Zenoh tools and wins over a file.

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
        help="a secured deployment (`zflock secure init DIR`): this node's credentials and the CA; tcp/ endpoints become tls/",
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

    With ``--secure DIR`` the base is DIR/<user>.json5 (DIR/router.json5 in router mode): the
    node's TLS and user/password settings from ``zflock secure init``; its endpoints use TLS.
    """
    secure: Path | None = getattr(args, "secure", None)
    if secure is not None:
        name = "router" if args.mode == "router" else user
        path = secure / f"{name}.json5"
        if name is None or not path.is_file():
            raise ZenohConfigError(f"--secure {secure}: no credentials {path} for {name!r} (made by `zflock secure init`)")
        args = argparse.Namespace(**{**vars(args), "config": str(path)})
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
    _insert(conf, "mode", args.mode)
    connect = args.connect or args.zenoh_default_connect
    listen = args.listen or args.zenoh_default_listen
    if secure is not None:  # a secured deployment speaks TLS only
        connect = ["tls/" + e.removeprefix("tcp/") if e.startswith("tcp/") else e for e in connect]
        listen = ["tls/" + e.removeprefix("tcp/") if e.startswith("tcp/") else e for e in listen]
    if connect:
        _insert(conf, "connect/endpoints", connect)
    if listen:
        _insert(conf, "listen/endpoints", listen)
    multicast = args.multicast_scouting
    if multicast is None:
        # Off unless the configuration file itself turned it on.
        multicast = json.loads(conf.get_json("scouting/multicast/enabled")) is True
    _insert(conf, "scouting/multicast/enabled", multicast)
    return conf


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
