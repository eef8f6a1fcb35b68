"""``zflock replay RUN.mcap [--live [PORT]] [--speed X]``: play a recording to Foxglove over WebSocket.

Every channel as recorded (the scene, odometry, commands, graph, health, ...), paced by the
log times at X times the recorded speed, on the same kind of server as ``zflock run --live``
(``zflock.tools.live``). A file cut short (a killed recorder) plays up to its last complete chunk.
Open it in Foxglove: "Open connection" -> "Foxglove WebSocket" -> ``ws://127.0.0.1:PORT``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from zflock.errors import RecordingError
from zflock.nodes.runner import StopSignals
from zflock.tools import live


def positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = float("nan")
    if not x > 0 or x == float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r}: a positive number")
    return x


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, metavar="RUN.mcap", help="the recording to play")
    p.add_argument("--live", nargs="?", type=int, const=live.DEFAULT_PORT, default=live.DEFAULT_PORT, metavar="PORT",
                   help=f"serve on 127.0.0.1:PORT (default {live.DEFAULT_PORT})")
    p.add_argument("--speed", type=positive, default=1.0, metavar="X", help="X times the recorded speed (default 1)")
    p.add_argument("--wait", type=positive, metavar="S", help="before playing, wait up to S wall seconds for a viewer to subscribe")


def records(path: Path) -> Iterator[tuple[str, str, bytes, bytes, int]]:
    """(topic, schema name, schema data, payload, log time) in file order, the schema-less skipped."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, after the generator is drained
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from exc
    with f:
        try:
            for schema, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if schema is not None:
                    yield channel.topic, schema.name, schema.data, message.data, message.log_time
        except (McapError, EOFError, ValueError) as exc:
            print(f"zflock replay: {path}: stopped at a damaged or unfinished record ({exc})", file=sys.stderr)


def _wait_for_viewer(server: live.Server, path: Path, timeout_s: float, stop: StopSignals) -> None:
    """Advertise the recording's channels, then wait (bounded poll) until a viewer subscribes to one."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - no summary (a cut file): channels appear as they play
        summary = None
    if summary is not None:
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            if schema is not None:
                server.channel(ch.topic, schema.name, lambda schema=schema: schema.data)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.requested and not server.watched():
        time.sleep(0.05)


def run(args: argparse.Namespace) -> int:
    if not args.recording.is_file():
        raise RecordingError(f"no recording at {args.recording}")
    stop = StopSignals()
    server = live.Server(f"zflock replay {args.recording.name}", args.live)
    print(f"zflock replay: {args.recording} at {args.speed:g}x on ws://127.0.0.1:{server.port} "
          "(Foxglove: Open connection -> Foxglove WebSocket)", file=sys.stderr)
    try:
        if args.wait:
            _wait_for_viewer(server, args.recording, args.wait, stop)
        sent = live.play(server, records(args.recording), args.speed, lambda: stop.requested)
    finally:
        server.close()
    print(f"zflock replay: {sent} messages served", file=sys.stderr)
    return 130 if stop.requested else 0
