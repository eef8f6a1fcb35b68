"""The skeleton every zflock node process shares: signals, logging, counted drops, wake-ups, exit code.

A node program is shaped like zenoh-python's examples: ``add_arguments(parser)`` adds its own
flags and the standard Zenoh ones (``zenoh_cli.add_zenoh_arguments``), ``main(conf, args, node)``
opens the session with ``with open_session(conf) as session:`` and does its work, and
``run(args)`` is one line: ``return runner.run(args, NAME, main)``. ``run`` sets up the log, the
SIGTERM/SIGINT handling and the drop counters (``Node``), builds the Zenoh configuration from the
flags, and turns a stop by signal into exit status 130.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from zflock import keys
from zflock.zenoh_cli import zenoh_config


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

    def __init__(self, signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT)) -> None:
        self.requested = False
        self.signum: int | None = None
        self._blocking = False
        for s in signals:  # () in tests that run a node's parts inside the test process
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
    """Counters of everything a node refused or survived, logged at most once a second per reason.

    With a ``sender`` (the robot id a refused message claims) it is also counted as
    ``<reason>.robot<sender>``: per reason and per sender, in the node's health counters.
    """

    def __init__(self, log: logging.Logger, interval_s: float = 1.0) -> None:
        self.log = log
        self.interval_s = interval_s
        self.counters: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._lock = threading.Lock()  # callbacks count from Zenoh's threads too

    def count(self, reason: str, detail: str = "", n: int = 1, sender: int | None = None) -> None:
        with self._lock:
            self.counters[reason] = c = self.counters.get(reason, 0) + n
            if sender is not None:
                per = f"{reason}.robot{sender}"
                self.counters[per] = self.counters.get(per, 0) + n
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


@dataclass
class Node:
    """What every node has besides its session: its name, log, stop flag and drop counters."""

    name: str
    log: logging.Logger
    stop: StopSignals
    drops: Drops


def run(args: argparse.Namespace, name: str, main: Callable[[zenoh.Config, argparse.Namespace, Node], int | None]) -> int:
    """Run one node program: ``main(conf, args, node)``; a stop by signal is exit status 130."""
    log = setup_logging(name)
    node = Node(name, log, StopSignals(), Drops(log))
    conf = zenoh_config(args, name)  # with --secure: this node's credentials
    try:
        return int(main(conf, args, node) or 0)
    except Stopped:
        log.warning("stopped by signal")
        return 130
