"""The ``zflock/<run>/viz/scene`` channel: a ``foxglove.SceneUpdate`` (robots as heading arrows, graph
edges as lines, obstacles as cylinders), its JSON Schema, and the builder that derives it from the
latest odometry per robot whenever a Graph is written, at ``scene_hz`` of simulated time.
"""

from __future__ import annotations

import math

import msgspec

from zflock import protocol
from zflock.config import Scenario

SCENE_HZ = 10.0  # SceneUpdates per second of simulated time
SCENE_STALE_NS = 1_000_000_000  # a robot without odometry for 1 s of simulated time is not drawn
SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
FRAME_ID = "world"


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


# --------------------------------------------------------------------------- schema
# Written out by hand in Foxglove's own layout (titles, descriptions, inline, no $ref): the
# Foxglove schema parser expects exactly that.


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


def _arrow() -> dict:
    return _obj(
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


def _cylinder() -> dict:
    return _obj(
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


def _line() -> dict:
    point3 = _obj("foxglove.Point3", "A point representing a position in 3D space", {a: _num(f"{a} coordinate position") for a in "xyz"})
    line_types = [("LINE_STRIP", 0, "Connected line segments: 0-1, 1-2, ..., (n-1)-n"), ("LINE_LOOP", 1, "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0"), ("LINE_LIST", 2, "Individual line segments: 0-1, 2-3, 4-5, ...")]
    return _obj(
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


def _entity() -> dict:
    return _obj(
        "foxglove.SceneEntity",
        "A visual element in a 3D scene. An entity may be composed of multiple primitives which all share the same frame of reference.",
        {
            "timestamp": _time("time", "Timestamp of the entity"),
            "frame_id": {"type": "string", "description": "Frame of reference"},
            "id": {"type": "string", "description": "Identifier for the entity. A entity will replace any prior entity on the same topic with the same `id`."},
            "lifetime": _time("duration", "Length of time (relative to `timestamp`) after which the entity should be automatically removed. Zero value indicates the entity should remain visible until it is replaced or deleted.", signed_sec=True),
            "frame_locked": {"type": "boolean", "description": "Whether the entity should keep its location in the fixed frame (false) or follow the frame specified in `frame_id` as it moves relative to the fixed frame (true)"},
            "arrows": _array(_arrow(), "Arrow primitives"),
            "cylinders": _array(_cylinder(), "Cylinder primitives"),
            "lines": _array(_line(), "Line primitives"),
        },
    )


def _deletion() -> dict:
    return _obj(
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


def scene_update_schema() -> dict:
    """JSON Schema of the foxglove.SceneUpdate subset in ``FxSceneUpdate`` (Foxglove's own layout: inline, no $ref)."""
    schema = _obj(
        SCENE_SCHEMA_NAME,
        "An update to the entities displayed in a 3D scene",
        {"deletions": _array(_deletion(), "Scene entities to delete"), "entities": _array(_entity(), "Scene entities to add or replace")},
    )
    return {"title": schema["title"], "description": schema["description"], "$comment": "subset of https://github.com/foxglove/schemas", "type": "object", "properties": schema["properties"]}


# --------------------------------------------------------------------------- builder

_ROBOT_COLOR = FxColor(0.12, 0.47, 0.71, 1.0)
_LEADER_COLOR = FxColor(0.84, 0.15, 0.16, 1.0)
_EDGE_COLOR = FxColor(0.5, 0.5, 0.5, 0.8)
_OBSTACLE_COLOR = FxColor(0.55, 0.34, 0.29, 0.7)
_IDENTITY = FxQuaternion(0.0, 0.0, 0.0, 1.0)
_ORIGIN = FxPose(FxVector3(0.0, 0.0, 0.0), _IDENTITY)
_FOREVER = FxTime(0, 0)


class SceneBuilder:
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
