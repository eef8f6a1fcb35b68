"""The ``zflock/<run>/viz/scene`` channel: a ``foxglove.SceneUpdate`` (robots as heading arrows labelled
with their ids, graph edges as lines, obstacles as cylinders), Foxglove's JSON Schema of it, and
the builder that derives it from the latest odometry per robot whenever a Graph is written, at
``scene_hz`` of simulated time. The live view (``zflock.tools.live``) sends the same messages.
"""

from __future__ import annotations

import json
import math

import msgspec

from zflock import protocol
from zflock.config import Scenario
from zflock.recording.foxglove_schema import SCENE_UPDATE

SCENE_HZ = 10.0  # SceneUpdates per second of simulated time
SCENE_STALE_NS = 1_000_000_000  # a robot without odometry for 1 s of simulated time is not drawn
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
FRAME_ID = "world"


# foxglove.SceneUpdate as Foxglove's official JSON Schema defines it (field names, order and
# types as in ``foxglove_schema.SCENE_UPDATE``, a verbatim copy of @foxglove/schemas' schema
# that tests/test_foxglove.py compares with the npm package). Every entity carries all 14 fields the
# schema requires; the primitive kinds zflock does not draw stay empty lists.


_SCHEMA_BYTES = SCENE_UPDATE.encode()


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


class FxKeyValuePair(msgspec.Struct):
    key: str
    value: str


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


class FxText(msgspec.Struct):
    pose: FxPose
    billboard: bool
    font_size: float
    scale_invariant: bool  # True: font_size in screen pixels
    color: FxColor
    text: str


class FxEntity(msgspec.Struct, kw_only=True):
    timestamp: FxTime
    frame_id: str
    id: str
    lifetime: FxTime  # a foxglove duration; 0 = until replaced
    frame_locked: bool = False
    metadata: list[FxKeyValuePair] = []
    arrows: list[FxArrow] = []
    cubes: list[dict] = []  # cubes, spheres, triangles and models: zflock draws none
    spheres: list[dict] = []
    cylinders: list[FxCylinder] = []
    lines: list[FxLine] = []
    triangles: list[dict] = []
    texts: list[FxText] = []
    models: list[dict] = []


class FxDeletion(msgspec.Struct):
    timestamp: FxTime
    type: int
    id: str


class FxSceneUpdate(msgspec.Struct):
    deletions: list[FxDeletion]
    entities: list[FxEntity]


def scene_update_schema_bytes() -> bytes:
    """Foxglove's official foxglove.SceneUpdate JSON Schema, as the recording carries it."""
    return _SCHEMA_BYTES


def scene_update_schema() -> dict:
    """Foxglove's official foxglove.SceneUpdate JSON Schema (@foxglove/schemas, inline, no $ref)."""
    return json.loads(scene_update_schema_bytes())


# --------------------------------------------------------------------------- builder

_ROBOT_COLOR = FxColor(0.12, 0.47, 0.71, 1.0)
_LEADER_COLOR = FxColor(0.84, 0.15, 0.16, 1.0)
_EDGE_COLOR = FxColor(0.5, 0.5, 0.5, 0.8)
_OBSTACLE_COLOR = FxColor(0.55, 0.34, 0.29, 0.7)
_LABEL_COLOR = FxColor(0.1, 0.1, 0.1, 1.0)
_odom_decoder = msgspec.json.Decoder(protocol.Odometry)
_graph_decoder = msgspec.json.Decoder(protocol.Graph)
_IDENTITY = FxQuaternion(0.0, 0.0, 0.0, 1.0)
_ORIGIN = FxPose(FxVector3(0.0, 0.0, 0.0), _IDENTITY)
_FOREVER = FxTime(0, 0)


class SceneBuilder:
    """Latest odometry per robot -> one SceneUpdate per ``period_ns`` of simulated time, on Graph messages."""

    def __init__(self, scn: Scenario, period_ns: int) -> None:
        self.period_ns = period_ns
        self.leader = scn.leader.id if scn.leader is not None else -1
        self.latest: dict[int, protocol.Odometry] = {}
        self.raw: dict[int, bytes] = {}  # odometry bytes not decoded yet, per robot (odom_raw)
        self.bucket: int | None = None
        self.obstacles = [
            FxCylinder(FxPose(FxVector3(o.x, o.y, 0.5), _IDENTITY), FxVector3(2 * o.radius, 2 * o.radius, 1.0), 1.0, 1.0, _OBSTACLE_COLOR)
            for o in scn.obstacles
        ]

    def odom(self, msg: protocol.Odometry) -> None:
        self.latest[msg.id] = msg

    def odom_raw(self, robot: int | None, payload: bytes) -> None:
        """An odometry's wire bytes (the recorder does not decode them); decoded only when a scene is drawn."""
        if robot is not None:
            self.raw[robot] = payload

    def graph_raw(self, t_ns: int, payload: bytes, log_time_ns: int) -> FxSceneUpdate | None:
        """``graph`` of a Graph's wire bytes: decoded (with the odometry since the last scene) only when a scene is due."""
        if t_ns // self.period_ns == self.bucket:
            return None
        try:
            g = _graph_decoder.decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return None  # the analysis counts it; the scene waits for the next graph
        for rid, p in self.raw.items():
            try:
                m = _odom_decoder.decode(p)
            except (msgspec.ValidationError, msgspec.DecodeError):
                continue
            if m.id == rid and all(math.isfinite(v) for v in (m.x, m.y, m.theta)):
                self.latest[rid] = m
        self.raw.clear()
        return self.graph(g, log_time_ns)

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
        labels = [FxText(FxPose(FxVector3(m.x, m.y, 0.4), _IDENTITY), True, 14.0, True, _LABEL_COLOR, str(i)) for i, m in sorted(shown.items())]

        def entity(name: str, **primitives) -> FxEntity:
            return FxEntity(timestamp=stamp, frame_id=FRAME_ID, id=name, lifetime=_FOREVER, **primitives)

        # Every update carries every entity, so a viewer that seeks anywhere shows the whole scene.
        return FxSceneUpdate(
            [], [entity("robots", arrows=arrows, texts=labels), entity("edges", lines=[edges]), entity("obstacles", cylinders=self.obstacles)]
        )
