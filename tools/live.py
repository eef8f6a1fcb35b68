"""The live view: a run's Zenoh traffic, or a recording, served over the Foxglove WebSocket protocol.

foxglove-sdk's server (subprotocol ``foxglove.sdk.v1``; open Foxglove, "Open connection",
``ws://HOST:PORT``) carries the same channels a recording has, named and typed alike: one per
``keys.channel(key)`` with zflock's JSON Schema, and ``zflock/<run>/viz/scene``, the
``foxglove.SceneUpdate`` built by ``recording.scene.SceneBuilder`` from odometry and graph.

``Bridge`` follows a live run (``zflock run --live``): it subscribes to what a viewer needs (odometry,
commands, graph, status, health, projection agents; not the robots' state traffic, the bulk of
a run, which the recording has) and puts every sample through ``protocol.Intake`` like any node.
``play`` serves a recording's channels as recorded, paced by their log times (``zflock replay``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable

import msgspec

from zflock import keys, protocol
from zflock.config import Scenario
from zflock.errors import LaunchError, ProtocolError
from zflock.recording import SCENE_HZ, SCENE_SCHEMA_NAME, scene_topic
from zflock.recording.scene import SceneBuilder, scene_update_schema_bytes
from zflock.recording.writer import schema_for, schema_name

DEFAULT_PORT = 8765
_scene_encoder = msgspec.json.Encoder()


def _foxglove():
    try:
        import foxglove
    except ImportError as exc:  # an optional extra: only the live view needs it
        raise LaunchError("the live view needs foxglove-sdk: pip install 'zflock[live]' (or pip install foxglove-sdk)") from exc
    return foxglove


class Server:
    """A foxglove-sdk WebSocket server with channels made on first use (topic -> schema name, JSON Schema bytes)."""

    def __init__(self, name: str, port: int, host: str = "127.0.0.1") -> None:
        self.fox = _foxglove()
        self.context = self.fox.Context()
        try:
            self.server = self.fox.start_server(name=name, host=host, port=port, context=self.context)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types for a taken port
            raise LaunchError(f"cannot serve the live view on {host}:{port}: {exc}") from exc
        self.channels: dict[str, object] = {}
        self.port = self.server.port

    def channel(self, topic: str, schema: str, schema_data: Callable[[], bytes]):
        ch = self.channels.get(topic)
        if ch is None:
            ch = self.channels[topic] = self.fox.Channel(
                topic, message_encoding="json", schema=self.fox.Schema(name=schema, encoding="jsonschema", data=schema_data()), context=self.context
            )
        return ch

    def log(self, topic: str, schema: str, schema_data: Callable[[], bytes], payload: bytes, log_time_ns: int) -> None:
        self.channel(topic, schema, schema_data).log(payload, log_time=log_time_ns)

    def watched(self) -> bool:
        """A viewer is subscribed to some channel."""
        return any(ch.has_sinks() for ch in list(self.channels.values()))

    def close(self) -> None:
        self.server.stop()


def live_keys(run: str) -> list[str]:
    """What the live view subscribes to (robot ids as ``*``)."""
    return [keys.channel(f(run, 0)) for f in (keys.odom, keys.cmd, keys.beta)] + [
        keys.graph(run), keys.status(run), keys.health(run, "*"),
    ]


class Bridge:
    """Zenoh samples of run ``run`` -> Foxglove channels (and the scene), on Zenoh's callback threads."""

    def __init__(self, server: Server, scn: Scenario, run: str) -> None:
        self.server = server
        self.run = run
        self.intake = protocol.Intake(run, scn.robots)
        self.scene = SceneBuilder(scn, round(1e9 / SCENE_HZ))
        self.scene_topic = scene_topic(run)
        self.epoch_ns = time.time_ns()
        self.counters = {"forwarded": 0, "refused": 0, "scenes": 0, "errors": 0}
        self.subscribers: list = []
        self.lock = threading.Lock()

    def attach(self, session) -> None:
        self.subscribers = [session.declare_subscriber(k, self.on_sample) for k in live_keys(self.run)]

    def on_sample(self, sample) -> None:
        # One Zenoh thread per subscriber: the lock keeps the scene's state and the channels whole.
        with self.lock:
            try:
                self.forward(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # noqa: BLE001 - Zenoh would print and swallow it; count it instead
                self.counters["errors"] += 1

    def forward(self, key: str, payload: bytes) -> None:
        try:
            msg = self.intake.take(key, payload)
        except ProtocolError:
            self.counters["refused"] += 1
            return
        t = type(msg)
        log_ns = self.epoch_ns + max(msg.t_ns, 0)
        self.server.log(keys.channel(key), schema_name(t), lambda: msgspec.json.encode(schema_for(t)), payload, log_ns)
        self.counters["forwarded"] += 1
        if t is protocol.Odometry:
            self.scene.odom(msg)
        elif t is protocol.Graph and (scene := self.scene.graph(msg, log_ns)) is not None:
            self.server.log(self.scene_topic, SCENE_SCHEMA_NAME, scene_update_schema_bytes, _scene_encoder.encode(scene), log_ns)
            self.counters["scenes"] += 1

    def close(self) -> None:
        for s in self.subscribers:
            s.undeclare()
        self.subscribers = []


def play(server: Server, records: Iterable[tuple[str, str, bytes, bytes, int]], speed: float, stop: Callable[[], bool]) -> int:
    """Serve (topic, schema name, schema data, payload, log time) in order, ``speed`` x as fast as recorded; messages sent."""
    start_wall = time.monotonic()
    first: int | None = None
    sent = 0
    for topic, schema, data, payload, log_ns in records:
        if stop():
            break
        first = log_ns if first is None else first
        delay = start_wall + (log_ns - first) * 1e-9 / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # pacing, not waiting for something: the recording's own clock
        server.log(topic, schema, lambda data=data: data, payload, log_ns)
        sent += 1
    return sent
