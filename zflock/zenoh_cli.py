"""What every zflock process shares: the standard Zenoh flags, and the plumbing of a node.

Flags (zenoh-python's examples' ``-m/-e/-l/-c`` set): ``add_zenoh_arguments`` adds them,
``zenoh_config`` builds a ``zenoh.Config`` from them. The base configuration is the ``-c`` file,
else the file named by ``ZENOH_CONFIG``, else Zenoh's defaults; flags override it.

Multicast scouting is **off** unless asked for: Zenoh's own default scouts on every network
interface, which a flock on one machine (or on a test loopback) must not do. ``--multicast-scouting``
turns it on, so does a configuration file that sets ``scouting/multicast/enabled`` itself;
``--no-multicast-scouting`` is accepted as in the Zenoh tools and wins over a file.

Node plumbing: ``StopSignals`` (SIGTERM/SIGINT -> a flag, and ``Stopped`` out of a blocking
``recv``), ``Drops`` (counted, rate-limited logged drops and callback errors).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from zflock import keys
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


def zenoh_config(args: argparse.Namespace) -> zenoh.Config:
    """The session configuration from the flags of ``add_zenoh_arguments`` (see the module doc)."""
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


# --------------------------------------------------------------------------- node plumbing


def tick_congestion(mode: str) -> zenoh.CongestionControl:
    """Congestion control of the run's data (odom, beta, state, cmd, rx, graph, status) in a run of ``mode``.

    Lockstep BLOCKs: nothing may be lost, and a slow receiver slowing everyone is what lockstep
    means. Realtime DROPs, as a radio would: with BLOCK one starved robot fills the router's queue
    towards it, the router stops reading the world's link, and after 5 s of that Zenoh closes the
    world's transport (seen with 50 robots on 2 cores); a stale sample is worth nothing there.
    """
    return zenoh.CongestionControl.BLOCK if mode == "lockstep" else zenoh.CongestionControl.DROP


def probability(text: str) -> float:
    """argparse type of a probability in [0, 1)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"{v} is not in [0, 1)")
    return v


def run_id(text: str) -> str:
    """argparse type of ``--run``: a bad run id is a usage error (exit 2) with the rule in it."""
    try:
        return keys.check_run(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


class Stopped(Exception):
    """SIGTERM or SIGINT arrived while the node was blocked in a wait."""


class StopSignals:
    """SIGTERM/SIGINT set ``requested``; inside ``blocking`` they also raise ``Stopped``.

    A node checks ``requested`` in its loop; it wraps a ``recv()`` (which has no timeout but
    lets Python signal handlers run) in ``blocking`` so that a stop interrupts the wait and
    nothing else, never a half-done write.
    """

    def __init__(self) -> None:
        self.requested = False
        self.signum: int | None = None
        self._blocking = False
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        self.requested = True
        self.signum = signum
        if self._blocking:
            raise Stopped(signum)

    def recv(self, handler: Any) -> Any:
        """``handler.recv()`` that a stop interrupts (raises ``Stopped``)."""
        if self.requested:
            raise Stopped(self.signum)
        self._blocking = True
        try:
            return handler.recv()
        finally:
            self._blocking = False


class Waker:
    """Wakes a node's blocking ``recv`` from a callback thread: an empty sample put locally on ``key``.

    ``close`` it before the session closes: a put racing the close fails ("Already borrowed")
    and leaves the process hanging at exit.
    """

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._session = session
        self.key = key
        self._lock = threading.Lock()
        self._open = True

    def wake(self) -> None:
        with self._lock:
            if self._open:
                self._session.put(self.key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def close(self) -> None:
        with self._lock:
            self._open = False


class Drops:
    """Counters of everything a node refused or survived, logged at most once a second per reason."""

    def __init__(self, log: logging.Logger, interval_s: float = 1.0) -> None:
        self.log = log
        self.interval_s = interval_s
        self.counters: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._lock = threading.Lock()  # callbacks count from Zenoh's threads too

    def count(self, reason: str, detail: str = "", n: int = 1) -> None:
        with self._lock:
            self.counters[reason] = c = self.counters.get(reason, 0) + n
            now = time.monotonic()
            due = now - self._last_log.get(reason, -1e9) >= self.interval_s
            if due:
                self._last_log[reason] = now
        if due:
            self.log.warning("dropped (%s, %d so far)%s", reason, c, f": {detail}" if detail else "")

    def guard(self, fn: Callable[..., None], name: str) -> Callable[..., None]:
        """Wrap a Zenoh callback: Zenoh prints and swallows exceptions, this counts and logs them."""

        def wrapped(*a: Any) -> None:
            try:
                fn(*a)
            except Exception as exc:  # noqa: BLE001 - a callback must never die silently
                self.count(f"callback_error_{name}", repr(exc))

        return wrapped


def setup_logging(name: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s.%(msecs)03d %(name)s %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
    return logging.getLogger(name)
