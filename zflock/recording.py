"""The one MCAP log format of every zflock run, written by ``zflock sim`` and ``zflock record`` alike.

- One channel per ``keys.channel(key)`` (the key expression with robot id / cell as ``*``), so a
  channel is one kind of message for all robots; JSON encoding with the msgspec JSON Schema in
  the form Foxglove parses (``_for_viewers``).
- log_time = ``epoch_ns + msg.t_ns`` (simulated time anchored at the run's wall-clock start),
  publish_time = wall clock when recorded; both integer nanoseconds.
- Metadata record ``zflock`` at the start: scenario TOML, seed, zflock version, start time, host,
  run id, mode; ``zflock.summary`` at close: message counts per channel, drops, invalid samples.
- ``zflock/<run>/viz/scene``: a ``foxglove.SceneUpdate`` (robots as heading arrows, graph edges as
  lines, obstacles as cylinders) derived here from the latest odometry per robot whenever a Graph
  is written, at ``scene_hz`` of simulated time, so Foxglove's 3D panel needs no set-up.
- Crash safety: chunks close at ``CHUNK_BYTES`` or ``FLUSH_INTERVAL_S`` of wall time, whichever
  comes first, and go to the OS at once (no Python buffer), so a SIGKILLed writer loses at most
  the open chunk: about half a second.
  ``close`` is idempotent, thread-safe, and may be called from a signal handler (see there).

Reading: ``open_recording`` uses the indexed summary on a finished file and scans the record
stream of a truncated one (a killed writer), saying so and where it ends. Messages are read by a
sequential walk over the chunks in file order, which is the same for both and much faster than
the ``mcap`` reader's per-message objects (``iter_chunks`` hands out payloads per channel).
"""

from __future__ import annotations

import io
import math
import os
import socket
import struct
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import msgspec
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Metadata
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

import zflock
from zflock import keys, protocol
from zflock.config import Scenario, parse_scenario, to_toml
from zflock.errors import ProtocolError, RecordingError, ScenarioError


CHUNK_BYTES = 256 * 1024  # uncompressed; ~0.4 s of a 15-robot realtime run (~4k msg/s, ~150 B)
FLUSH_INTERVAL_S = 0.5  # wall: a chunk is closed and handed to the OS at least this often
SCENE_HZ = 10.0  # SceneUpdates per second of simulated time
SCENE_STALE_NS = 1_000_000_000  # a robot without odometry for 1 s of simulated time is not drawn
METADATA_NAME = "zflock"
SUMMARY_NAME = "zflock.summary"
INVALID_TOPIC_LEAF = "_invalid"  # zflock/<run>/_invalid: payloads that failed validation, kept raw
SCENE_TOPIC_LEAF = "viz/scene"
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
FRAME_ID = "world"
MCAP_MAGIC = b"\x89MCAP0\r\n"


class InvalidSample(msgspec.Struct, kw_only=True):
    """A sample that failed decoding or validation, kept so that nothing received is lost."""

    key: str
    error: str
    payload: str  # the raw bytes, latin-1 decoded (lossless)
    wall_ns: int


@dataclass
class RunInfo:
    run: str
    scenario_toml: str
    seed: int
    mode: str  # "sim", "lockstep", "realtime"
    epoch_ns: int  # wall clock at simulated t = 0
    robots: int
    version: str = zflock.__version__
    host: str = field(default_factory=socket.gethostname)
    started_ns: int = field(default_factory=time.time_ns)

    def as_metadata(self) -> dict[str, str]:
        return {
            "run": self.run,
            "scenario_toml": self.scenario_toml,
            "seed": str(self.seed),
            "mode": self.mode,
            "epoch_ns": str(self.epoch_ns),
            "robots": str(self.robots),
            "zflock_version": self.version,
            "host": self.host,
            "started_ns": str(self.started_ns),
        }

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> RunInfo:
        try:
            return cls(
                run=md["run"],
                scenario_toml=md["scenario_toml"],
                seed=int(md["seed"]),
                mode=md["mode"],
                epoch_ns=int(md["epoch_ns"]),
                robots=int(md["robots"]),
                version=md.get("zflock_version", "?"),
                host=md.get("host", "?"),
                started_ns=int(md.get("started_ns", "0")),
            )
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"zflock metadata record is incomplete: {exc}") from exc

    @classmethod
    def for_scenario(cls, scn: Scenario, run: str, mode: str, epoch_ns: int | None = None) -> RunInfo:
        return cls(
            run=run,
            scenario_toml=to_toml(scn),
            seed=scn.seed,
            mode=mode,
            epoch_ns=time.time_ns() if epoch_ns is None else epoch_ns,
            robots=scn.robots,
        )

    def scenario(self) -> Scenario:
        """The recorded scenario, re-validated."""
        try:
            return parse_scenario(self.scenario_toml, f"recorded scenario of run {self.run!r}")
        except ScenarioError as exc:
            raise RecordingError(str(exc)) from exc


def scene_topic(run: str) -> str:
    return f"{keys.run_prefix(run)}/{SCENE_TOPIC_LEAF}"


def invalid_topic(run: str) -> str:
    return f"{keys.run_prefix(run)}/{INVALID_TOPIC_LEAF}"


# --------------------------------------------------------------------------- Foxglove scene
# The subset of foxglove.SceneUpdate that zflock emits, field names and types as in the public
# Foxglove schemas (github.com/foxglove/schemas, jsonschema/SceneUpdate.json).


class FxVector3(msgspec.Struct):
    x: float
    y: float
    z: float


class FxQuaternion(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class FxPose(msgspec.Struct):
    position: FxVector3
    orientation: FxQuaternion


class FxColor(msgspec.Struct):
    r: float
    g: float
    b: float
    a: float


class FxTime(msgspec.Struct):
    sec: int
    nsec: int


class FxArrow(msgspec.Struct):
    pose: FxPose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: FxColor


class FxCylinder(msgspec.Struct):
    pose: FxPose
    size: FxVector3
    bottom_scale: float
    top_scale: float
    color: FxColor


class FxLine(msgspec.Struct):
    type: int  # foxglove.LineType: 2 = LINE_LIST (segments 0-1, 2-3, ...)
    pose: FxPose
    thickness: float
    scale_invariant: bool
    points: list[FxVector3]  # foxglove.Point3 has the same fields
    color: FxColor
    colors: list[FxColor]
    indices: list[int]


class FxEntity(msgspec.Struct):
    timestamp: FxTime
    frame_id: str
    id: str
    lifetime: FxTime  # a foxglove duration; 0 = until replaced
    frame_locked: bool
    arrows: list[FxArrow]
    cylinders: list[FxCylinder]
    lines: list[FxLine]


class FxDeletion(msgspec.Struct):
    timestamp: FxTime
    type: int
    id: str


class FxSceneUpdate(msgspec.Struct):
    deletions: list[FxDeletion]
    entities: list[FxEntity]


def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _obj(title: str, desc: str, props: dict) -> dict:
    return {"title": title, "description": desc, "type": "object", "properties": props}


def _vector3(desc: str) -> dict:
    return _obj("foxglove.Vector3", desc, {a: _num(f"{a} coordinate length") for a in "xyz"})


def _pose(desc: str) -> dict:
    return _obj(
        "foxglove.Pose",
        desc,
        {
            "position": _vector3("Point denoting position in 3D space"),
            "orientation": _obj(
                "foxglove.Quaternion", "Quaternion denoting orientation in 3D space", {a: _num(f"{a} value") for a in "xyzw"}
            ),
        },
    )


def _color(desc: str) -> dict:
    names = {"r": "Red", "g": "Green", "b": "Blue", "a": "Alpha"}
    return _obj("foxglove.Color", desc, {c: _num(f"{n} value between 0 and 1") for c, n in names.items()})


def _time(title: str, desc: str, signed_sec: bool = False) -> dict:
    sec = {"type": "integer"} if signed_sec else {"type": "integer", "minimum": 0}
    return {
        "type": "object",
        "title": title,
        "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
        "description": desc,
    }


def _array(items: dict, desc: str) -> dict:
    return {"type": "array", "items": items, "description": desc}


def scene_update_schema() -> dict:
    """JSON Schema of the foxglove.SceneUpdate subset in ``FxSceneUpdate`` (Foxglove's own layout: inline, no $ref)."""
    arrow = _obj(
        "foxglove.ArrowPrimitive",
        "A primitive representing an arrow",
        {
            "pose": _pose("Position of the arrow's tail and orientation of the arrow. Identity orientation means the arrow points in the +x direction."),
            "shaft_length": _num("Length of the arrow shaft"),
            "shaft_diameter": _num("Diameter of the arrow shaft"),
            "head_length": _num("Length of the arrow head"),
            "head_diameter": _num("Diameter of the arrow head"),
            "color": _color("Color of the arrow"),
        },
    )
    cylinder = _obj(
        "foxglove.CylinderPrimitive",
        "A primitive representing a cylinder, elliptic cylinder, or truncated cone",
        {
            "pose": _pose("Position of the center of the cylinder and orientation of the cylinder. The flat face(s) are perpendicular to the z-axis."),
            "size": _vector3("Size of the cylinder's bounding box"),
            "bottom_scale": _num("0-1, ratio of the diameter of the cylinder's bottom face (min z) to the bottom of the bounding box"),
            "top_scale": _num("0-1, ratio of the diameter of the cylinder's top face (max z) to the top of the bounding box"),
            "color": _color("Color of the cylinder"),
        },
    )
    point3 = _obj("foxglove.Point3", "A point representing a position in 3D space", {a: _num(f"{a} coordinate position") for a in "xyz"})
    line_types = [("LINE_STRIP", 0, "Connected line segments: 0-1, 1-2, ..., (n-1)-n"), ("LINE_LOOP", 1, "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0"), ("LINE_LIST", 2, "Individual line segments: 0-1, 2-3, 4-5, ...")]
    line = _obj(
        "foxglove.LinePrimitive",
        "A primitive representing a series of points connected by lines",
        {
            "type": {
                "title": "foxglove.LineType",
                "description": "Drawing primitive to use for lines",
                "oneOf": [{"title": t, "const": c, "description": d} for t, c, d in line_types],
            },
            "pose": _pose("Origin of lines relative to reference frame"),
            "thickness": _num("Line thickness"),
            "scale_invariant": {"type": "boolean", "description": "Indicates whether `thickness` is a fixed size in screen pixels (true), or specified in world coordinates and scales with distance from the camera (false)"},
            "points": _array(point3, "Points along the line"),
            "color": _color("Solid color to use for the whole line. One of `color` or `colors` must be provided."),
            "colors": _array(_color("A color in RGBA format"), "Per-point colors (if specified, must have the same length as `points`). One of `color` or `colors` must be provided."),
            "indices": _array({"type": "integer", "minimum": 0}, "Indices into the `points` and `colors` attribute arrays, which can be used to avoid duplicating attribute data."),
        },
    )
    entity = _obj(
        "foxglove.SceneEntity",
        "A visual element in a 3D scene. An entity may be composed of multiple primitives which all share the same frame of reference.",
        {
            "timestamp": _time("time", "Timestamp of the entity"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "id": {"type": "string", "description": "Identifier for the entity. A entity will replace any prior entity on the same topic with the same `id`."},
            "lifetime": _time("duration", "Length of time (relative to `timestamp`) after which the entity should be automatically removed. Zero value indicates the entity should remain visible until it is replaced or deleted.", signed_sec=True),
            "frame_locked": {"type": "boolean", "description": "Whether the entity should keep its location in the fixed frame (false) or follow the frame specified in `frame_id` as it moves relative to the fixed frame (true)"},
            "arrows": _array(arrow, "Arrow primitives"),
            "cylinders": _array(cylinder, "Cylinder primitives"),
            "lines": _array(line, "Line primitives"),
        },
    )
    deletion = _obj(
        "foxglove.SceneEntityDeletion",
        "Command to remove previously published entities",
        {
            "timestamp": _time("time", "Timestamp of the deletion. Only matching entities earlier than this timestamp will be deleted."),
            "type": {
                "title": "foxglove.SceneEntityDeletionType",
                "description": "Type of deletion action to perform",
                "oneOf": [
                    {"title": "MATCHING_ID", "const": 0, "description": "Delete the existing entity on the same topic that has the provided `id`"},
                    {"title": "ALL", "const": 1, "description": "Delete all existing entities on the same topic"},
                ],
            },
            "id": {"type": "string", "description": "Identifier which must match if `type` is `MATCHING_ID`."},
        },
    )
    schema = _obj(
        SCENE_SCHEMA_NAME,
        "An update to the entities displayed in a 3D scene",
        {"deletions": _array(deletion, "Scene entities to delete"), "entities": _array(entity, "Scene entities to add or replace")},
    )
    return {"title": schema["title"], "description": schema["description"], "$comment": "subset of https://github.com/foxglove/schemas", "type": "object", "properties": schema["properties"]}


_ROBOT_COLOR = FxColor(0.12, 0.47, 0.71, 1.0)
_LEADER_COLOR = FxColor(0.84, 0.15, 0.16, 1.0)
_EDGE_COLOR = FxColor(0.5, 0.5, 0.5, 0.8)
_OBSTACLE_COLOR = FxColor(0.55, 0.34, 0.29, 0.7)
_IDENTITY = FxQuaternion(0.0, 0.0, 0.0, 1.0)
_ORIGIN = FxPose(FxVector3(0.0, 0.0, 0.0), _IDENTITY)
_FOREVER = FxTime(0, 0)


class _SceneBuilder:
    """Latest odometry per robot -> one SceneUpdate per ``period_ns`` of simulated time, on Graph messages."""

    def __init__(self, scn: Scenario, period_ns: int) -> None:
        self.period_ns = period_ns
        self.leader = scn.leader.id if scn.leader is not None else -1
        self.latest: dict[int, protocol.Odometry] = {}
        self.bucket: int | None = None
        self.obstacles = [
            FxCylinder(FxPose(FxVector3(o.x, o.y, 0.5), _IDENTITY), FxVector3(2 * o.radius, 2 * o.radius, 1.0), 1.0, 1.0, _OBSTACLE_COLOR)
            for o in scn.obstacles
        ]

    def odom(self, msg: protocol.Odometry) -> None:
        self.latest[msg.id] = msg

    def graph(self, g: protocol.Graph, log_time_ns: int) -> FxSceneUpdate | None:
        bucket = g.t_ns // self.period_ns
        if bucket == self.bucket:
            return None
        self.bucket = bucket
        stamp = FxTime(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000)
        shown = {i: m for i, m in self.latest.items() if g.t_ns - m.t_ns <= SCENE_STALE_NS}
        arrows = [
            FxArrow(
                FxPose(FxVector3(m.x, m.y, 0.0), FxQuaternion(0.0, 0.0, math.sin(m.theta / 2), math.cos(m.theta / 2))),
                0.6, 0.12, 0.3, 0.3, _LEADER_COLOR if i == self.leader else _ROBOT_COLOR,
            )
            for i, m in sorted(shown.items())
        ]
        points: list[FxVector3] = []  # protocol.decode lets unequal src/dst through: pair what pairs
        for a, b in sorted({(min(s, d), max(s, d)) for s, d in zip(g.src, g.dst, strict=False) if s in shown and d in shown}):
            pa, pb = shown[a], shown[b]
            points += (FxVector3(pa.x, pa.y, 0.0), FxVector3(pb.x, pb.y, 0.0))
        edges = FxLine(2, _ORIGIN, 0.04, False, points, _EDGE_COLOR, [], [])

        def entity(name: str, arrows=(), cylinders=(), lines=()) -> FxEntity:
            return FxEntity(stamp, FRAME_ID, name, _FOREVER, False, list(arrows), list(cylinders), list(lines))

        # Every update carries every entity, so a viewer that seeks anywhere shows the whole scene.
        return FxSceneUpdate([], [entity("robots", arrows=arrows), entity("edges", lines=[edges]), entity("obstacles", cylinders=self.obstacles)])


# --------------------------------------------------------------------------- writing


_SCHEMAS: dict[type, dict] = {}


def _for_viewers(schema: dict) -> dict:
    """msgspec's schema as Foxglove parses JSON Schemas: ``$ref``s inlined, a "type" on every field
    (msgspec leaves it off string enums such as the message tag) and "properties" on every object
    (a free-form map gets an empty one). Still a JSON Schema that validates the same messages."""
    defs = schema.get("$defs", {})

    def walk(node):
        if isinstance(node, list):
            return [walk(v) for v in node]
        if not isinstance(node, dict):
            return node
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            return walk(defs[ref.removeprefix("#/$defs/")])
        out = {k: walk(v) for k, v in node.items() if k != "$defs"}
        if "type" not in out and "enum" in out and all(isinstance(v, str) for v in out["enum"]):
            out["type"] = "string"
        if out.get("type") == "object" and "properties" not in out:
            out["properties"] = {}
        return out

    return walk(schema)


def schema_for(t: type) -> dict:
    """The JSON Schema a channel of messages of type ``t`` carries."""
    s = _SCHEMAS.get(t)
    if s is None:
        s = _SCHEMAS[t] = _for_viewers(protocol.json_schema(t) if t in protocol.MESSAGE_TYPES else msgspec.json.schema(t))
    return s


class _OsFile:
    """A write-only file that hands every write straight to the OS, where a SIGKILL cannot take it back.

    The mcap writer writes whole records (a chunk and its indexes at a time), so this costs a few
    system calls per chunk; a Python buffer would instead hold a chunk's tail until the next one.
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fileno(self) -> int:
        return self._fd

    def close(self) -> None:
        os.close(self._fd)


_scene_encoder = msgspec.json.Encoder()
_KEY_CACHE = 65536
_U64_MAX = 2**64 - 1


def _clamp(ns: int) -> int:
    """MCAP times are unsigned 64-bit; a valid message may still say t_ns < -epoch (it is kept, at time 0)."""
    return min(max(ns, 0), _U64_MAX)


class Recorder:
    """Writes one run's MCAP file.

    Thread-safe (Zenoh callbacks run on their own threads). ``close`` may be called from a signal
    handler: if the handler interrupted a ``write`` on the same thread, the file is finished as
    soon as that write returns, so the handler should then set a stop flag rather than raise.
    Writes after close are counted in ``drops["after_close"]`` and ignored.
    """

    def __init__(
        self,
        path: str | Path,
        info: RunInfo,
        *,
        chunk_bytes: int = CHUNK_BYTES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        scene_hz: float = SCENE_HZ,
    ) -> None:
        self.path = Path(path)
        self.info = info
        keys.check_run(info.run)
        scn = info.scenario()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = _OsFile(self.path)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"zflock {zflock.__version__}")
        self._writer.add_metadata(METADATA_NAME, info.as_metadata())
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._topic_of_key: dict[str, str] = {}
        self._scene_topic = scene_topic(info.run)
        self._invalid_topic = invalid_topic(info.run)
        self._scene = _SceneBuilder(scn, round(1e9 / scene_hz)) if scene_hz > 0 else None
        self._lock = threading.Lock()
        self._local = threading.local()  # .inside: this thread is in write()
        self._close_pending = False
        self.counts: dict[str, int] = {}
        self.drops: dict[str, int] = {}
        self.closed = False

    # -- channels
    def _schema_id(self, name: str, schema: dict) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=msgspec.json.encode(schema))
            self._schemas[name] = sid
        return sid

    def _channel_id(self, topic: str, schema_name: str, schema: dict) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schema_id(schema_name, schema))
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    # -- messages (call _add only under the lock)
    def _add(self, topic: str, schema_name: str, schema: dict, payload: bytes, log_time_ns: int, publish_time_ns: int | None) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel_id(topic, schema_name, schema)
        seq = self._seq[cid] = self._seq[cid] + 1
        pub = time.time_ns() if publish_time_ns is None else _clamp(publish_time_ns)
        self._writer.add_message(cid, log_time=log_time_ns, data=payload, publish_time=pub, sequence=seq)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval_s:
            self._writer.flush()  # finishes the open chunk and hands it to the OS
            self._last_flush = now

    def _enter(self) -> bool:
        self._local.inside = True
        self._lock.acquire()
        if self.closed:
            self.drops["after_close"] = self.drops.get("after_close", 0) + 1
            self._exit()
            return False
        return True

    def _exit(self) -> None:
        self._lock.release()
        self._local.inside = False
        if self._close_pending:
            self.close()

    def write_raw(self, topic: str, schema_name: str, schema: dict, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if not self._enter():
            return
        try:
            self._add(topic, schema_name, schema, payload, _clamp(log_time_ns), publish_time_ns)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        finally:
            self._exit()

    def write(self, key: str, msg: protocol.Message, payload: bytes | None = None, publish_time_ns: int | None = None) -> None:
        """Record ``msg`` as sent on ``key``; ``payload`` are its wire bytes if at hand (else encoded here)."""
        t = type(msg)
        topic = self._topic_of_key.get(key)
        if topic is None:
            if len(self._topic_of_key) >= _KEY_CACHE:  # bounded even if someone floods the key space
                self._topic_of_key.clear()
            topic = self._topic_of_key[key] = keys.channel(key)
        data = protocol.encode(msg) if payload is None else bytes(payload)
        log_ns = _clamp(self.info.epoch_ns + msg.t_ns)
        if not self._enter():
            return
        try:
            self._add(topic, t.__name__, schema_for(t), data, log_ns, publish_time_ns)
            if self._scene is not None:
                if t is protocol.Odometry:
                    self._scene.odom(msg)
                elif t is protocol.Graph:
                    scene = self._scene.graph(msg, log_ns)
                    if scene is not None:
                        self._add(self._scene_topic, SCENE_SCHEMA_NAME, _SCENE_SCHEMA, _scene_encoder.encode(scene), log_ns, publish_time_ns)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        finally:
            self._exit()

    def write_invalid(self, key: str, error: str, payload: bytes, wall_ns: int) -> None:
        """Keep a sample that failed ``protocol.decode`` (raw bytes, the reason), on ``zflock/<run>/_invalid``."""
        rec = InvalidSample(key=key, error=error, payload=bytes(payload).decode("latin-1"), wall_ns=wall_ns)
        self.write_raw(self._invalid_topic, "InvalidSample", schema_for(InvalidSample), msgspec.json.encode(rec), wall_ns, wall_ns)

    def count_drop(self, reason: str, n: int = 1) -> None:
        """Count samples the caller could not record (e.g. a full queue); written to the summary at close."""
        with self._lock:
            self.drops[reason] = self.drops.get(reason, 0) + n

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        if self._enter():
            try:
                self._writer.add_metadata(name, data)
            finally:
                self._exit()

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (a writer idle for long may call this)."""
        if self._enter():
            try:
                self._writer.flush()
                self._last_flush = time.monotonic()
            finally:
                self._exit()

    def summary(self) -> dict[str, str]:
        """The ``zflock.summary`` metadata: counts per channel, drops, invalid samples (JSON-valued)."""
        return {
            "messages": str(sum(self.counts.values())),
            "channels": msgspec.json.encode(self.counts).decode(),
            "drops": msgspec.json.encode(self.drops).decode(),
            "invalid": str(self.counts.get(self._invalid_topic, 0)),
            "closed_ns": str(time.time_ns()),
        }

    def close(self) -> None:
        """Finish the file: summary metadata, chunk, index, footer, fsync. Idempotent."""
        if self.closed:
            return
        if getattr(self._local, "inside", False):
            self._close_pending = True  # a signal handler interrupted write() on this thread
            return
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._close_pending = False
            try:
                self._writer.add_metadata(SUMMARY_NAME, self.summary())
                self._writer.finish()
                os.fsync(self._file.fileno())
            except OSError as exc:
                raise RecordingError(f"cannot finish {self.path}: {exc}") from exc
            finally:
                self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_SCENE_SCHEMA = scene_update_schema()


# --------------------------------------------------------------------------- reading

_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
_RECORD_HEAD_CID = struct.Struct("<BQH")  # opcode, length, and a message's channel id
_OP_MESSAGE, _OP_CHANNEL = int(Opcode.MESSAGE), int(Opcode.CHANNEL)
_MESSAGE_PREFIX = 9 + 22  # record header + message fields before the payload


def _parse(record_type, body: bytes):
    return record_type.read(ReadDataStream(io.BytesIO(body)))


@dataclass
class ChunkBatch:
    """The payloads of one chunk, grouped by topic in file order; ``end_offset``: file position after the chunk."""

    end_offset: int
    payloads: dict[str, list[bytes]]


@dataclass
class _Scan:
    metadata: dict[str, dict[str, str]]
    chunks: int
    end_offset: int  # end of the last complete record
    size: int
    data_end: bool  # the data section ended properly (only the summary may be missing)
    last_log_ns: int | None
    error: str


@dataclass
class Recording:
    """An opened recording: its run info, and whether (and where) it was cut short.

    The readers skip what they cannot read and count it: ``corrupt_chunks`` (bad CRC or
    compression) and, in ``decoded``, ``undecodable`` messages.
    """

    path: Path
    info: RunInfo
    truncated: bool
    note: str  # human-readable: where a truncated file ends
    metadata: dict[str, dict[str, str]]
    end_offset: int | None = None  # truncated: the file position after the last complete record
    corrupt_chunks: int = 0
    undecodable: int = 0

    @property
    def summary(self) -> dict | None:
        """The recorder's ``zflock.summary`` (counts per channel, drops, invalid), None if it never closed."""
        s = self.metadata.get(SUMMARY_NAME)
        if s is None:
            return None
        try:
            return {
                "messages": int(s["messages"]),
                "channels": msgspec.json.decode(s["channels"]),
                "drops": msgspec.json.decode(s["drops"]),
                "invalid": int(s["invalid"]),
            }
        except (KeyError, ValueError, msgspec.DecodeError):
            return None

    def _chunk_buffers(self, channels: dict[int, str]) -> Iterator[tuple[bytes, int]]:
        """(uncompressed records, file offset after the chunk) per readable chunk; top-level channels go into ``channels``."""
        self.corrupt_chunks = 0
        with open(self.path, "rb") as f:
            records, _why = _top_records(f, self.path.stat().st_size)
            for opcode, body, end in records:
                if opcode == Opcode.CHANNEL:
                    c = _parse(Channel, body)
                    channels[c.id] = c.topic
                elif opcode == Opcode.CHUNK:
                    try:
                        stream, n = get_chunk_data_stream(_parse(Chunk, body), validate_crc=True)
                        yield stream.read(n), end
                    except Exception:  # noqa: BLE001 - bad CRC, unknown or broken compression: skip, count
                        self.corrupt_chunks += 1

    def _walk(self, buf: bytes, channels: dict[int, str], ordered: bool):
        """The message records in ``buf``, learning channels on the way.

        ordered: [(channel id, payload, log_time_ns, publish_time_ns)] in record order; else
        {channel id: [payload]} (the fast path: one loop, no per-message calls).
        """
        head = _RECORD_HEAD_CID.unpack_from
        fields = _MESSAGE_FIELDS.unpack_from
        flat: list[tuple[int, bytes, int, int]] = []
        groups: defaultdict[int, list[bytes]] = defaultdict(list)
        o, n = 0, len(buf)
        buf += b"\0\0"  # so that the header-and-channel unpack never runs off the end
        try:
            while o < n:
                op, ln, cid = head(buf, o)  # cid is meaningful only for messages
                if op == _OP_MESSAGE:
                    if o + 9 + ln > n:
                        raise ValueError("message runs past the chunk")
                    if ordered:
                        _cid, _seq, log_t, pub_t = fields(buf, o + 9)
                        flat.append((cid, buf[o + _MESSAGE_PREFIX : o + 9 + ln], log_t, pub_t))
                    else:
                        groups[cid].append(buf[o + _MESSAGE_PREFIX : o + 9 + ln])
                elif op == _OP_CHANNEL:
                    c = _parse(Channel, buf[o + 9 : o + 9 + ln])
                    channels[c.id] = c.topic
                o += 9 + ln
        except (struct.error, McapError, ValueError, UnicodeDecodeError):
            self.corrupt_chunks += 1  # CRC-valid but malformed inside: keep what was walked
        return flat if ordered else groups

    def iter_chunks(self, topics: set[str] | None = None) -> Iterator[ChunkBatch]:
        """Every chunk's payloads of ``topics`` (all if None) grouped by topic, in file order; corrupt chunks skipped."""
        channels: dict[int, str] = {}
        for buf, end in self._chunk_buffers(channels):
            payloads: dict[str, list[bytes]] = {}
            for cid, g in self._walk(buf, channels, ordered=False).items():
                topic = channels.get(cid)
                if topic is not None and (topics is None or topic in topics):
                    payloads.setdefault(topic, []).extend(g)
            yield ChunkBatch(end, payloads)

    def messages(self, topics: list[str] | None = None) -> Iterator[tuple[str, bytes, int, int]]:
        """(topic, payload, log_time_ns, publish_time_ns) in file order (log-time order per writer)."""
        wanted = set(topics) if topics is not None else None
        channels: dict[int, str] = {}
        for buf, _end in self._chunk_buffers(channels):
            for cid, payload, log_t, pub_t in self._walk(buf, channels, ordered=True):
                topic = channels.get(cid)
                if topic is not None and (wanted is None or topic in wanted):
                    yield topic, payload, log_t, pub_t

    def decoded(self, topics: list[str] | None = None) -> Iterator[tuple[str, protocol.Message]]:
        """Every zflock message that passes ``protocol.decode`` for this run; the others are counted in ``undecodable``."""
        dec = protocol.decoder()
        self.undecodable = 0
        for topic, payload, _lt, _pt in self.messages(topics):
            if topic.endswith((INVALID_TOPIC_LEAF, SCENE_TOPIC_LEAF)):
                continue
            try:
                yield topic, protocol.decode(dec, payload, run=self.info.run, robots=self.info.robots)
            except ProtocolError:
                self.undecodable += 1


def _top_records(f, size: int) -> tuple[Iterator[tuple[int, bytes, int]], list[str]]:
    """Walk the top-level records after the magic; the iterator stops at the footer or a cut-off record.

    The second element collects, once the iterator is exhausted, why it stopped early ("" at a clean end).
    """
    why: list[str] = []
    wanted = {Opcode.CHUNK, Opcode.CHANNEL, Opcode.METADATA, Opcode.DATA_END}

    def gen() -> Iterator[tuple[int, bytes, int]]:
        f.seek(len(MCAP_MAGIC))
        pos = len(MCAP_MAGIC)
        while True:
            head = f.read(9)
            if len(head) == 0:
                why.append(f"ends without a footer at byte {pos}")
                return
            if len(head) < 9:
                why.append(f"cut off inside a record header at byte {pos}")
                return
            opcode, length = _RECORD_HEADER.unpack(head)
            end = pos + 9 + length
            if end > size:
                why.append(f"cut off inside a {_opname(opcode)} record at byte {pos}")
                return
            if opcode in wanted:
                body = f.read(length)
                yield opcode, body, end
                if opcode == Opcode.DATA_END:
                    return
            else:
                if opcode == Opcode.FOOTER:
                    return
                f.seek(length, os.SEEK_CUR)
            pos = end

    return gen(), why


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode})"


def open_recording(path: str | Path) -> Recording:
    """Open a zflock recording; RecordingError if it is missing, not MCAP, or not zflock's."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no recording at {path}")
    try:
        with open(path, "rb") as f:
            magic = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from exc
    if magic != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file")
    metadata: dict[str, dict[str, str]] = {}
    truncated = False
    note = ""
    end_offset = None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is None:
                raise McapError("no summary section")
            for md in reader.iter_metadata():
                metadata[md.name] = dict(md.metadata)
    except Exception:  # noqa: BLE001 - any failure of the indexed reader means: read it as a stream
        scan = _scan_stream(path)
        metadata = scan.metadata
        truncated = True
        end_offset = scan.end_offset
        note = _truncation_note(scan, metadata)
    if METADATA_NAME not in metadata:
        raise RecordingError(f"{path}: not a zflock recording (no '{METADATA_NAME}' metadata record)")
    return Recording(path, RunInfo.from_metadata(metadata[METADATA_NAME]), truncated, note, metadata, end_offset)


def _scan_stream(path: Path) -> _Scan:
    """Metadata and the end point of a file without a (readable) summary: a killed writer."""
    metadata: dict[str, dict[str, str]] = {}
    chunks = 0
    end_offset = len(MCAP_MAGIC)
    data_end = False
    last_log = None
    size = path.stat().st_size
    with open(path, "rb") as f:
        it, why = _top_records(f, size)
        for opcode, body, end in it:
            end_offset = end
            if opcode == Opcode.METADATA:
                md = _parse(Metadata, body)
                metadata[md.name] = dict(md.metadata)
            elif opcode == Opcode.CHUNK:
                chunks += 1
                (_start, end_t) = struct.unpack_from("<QQ", body, 0)
                last_log = end_t if last_log is None else max(last_log, end_t)
            elif opcode == Opcode.DATA_END:
                data_end = True
    return _Scan(metadata, chunks, end_offset, size, data_end, last_log, why[0] if why else "")


def _truncation_note(scan: _Scan, metadata: dict[str, dict[str, str]]) -> str:
    if scan.data_end:
        return f"summary missing or unreadable (the writer stopped while finishing); all {scan.chunks} chunks are intact"
    note = f"truncated: {scan.error or 'no summary'}; {scan.chunks} complete chunks up to byte {scan.end_offset} of {scan.size}"
    if scan.last_log_ns is not None:
        try:
            epoch = int(metadata[METADATA_NAME]["epoch_ns"])
            note += f", data up to t = {(scan.last_log_ns - epoch) * 1e-9:.3f} s of simulated time"
        except (KeyError, ValueError):
            note += f", last log_time {scan.last_log_ns} ns"
    return note
