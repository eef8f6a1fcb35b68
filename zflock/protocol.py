"""The wire protocol: every message any zflock node sends, as msgspec Structs in one tagged union.

Encoding is JSON (msgspec), so the recorder can store a sample's bytes as they travelled and
Foxglove can display them with the JSON Schemas generated from these Structs. Time is integer
nanoseconds everywhere (``*_ns``); simulated time is ``t_ns``, wall-clock (``time.time_ns``)
stamps are ``wall_ns``/``sent_ns``. Ids are 0-based robot indices.

Evolve a message only by appending fields with defaults (msgspec's schema-evolution rules), so
that old recordings still decode. Build one ``Decoder`` per node at start-up with ``decoder()``
and check what it returns with ``validate``: a malformed or hostile message raises
``ProtocolError`` for the node to count and log, never to crash on.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

import msgspec
from msgspec import Meta, Struct

from zflock.errors import ProtocolError

Tick = Annotated[int, Meta(ge=0, le=2**62)]
RobotId = Annotated[int, Meta(ge=0, le=10_000_000)]
Nanos = Annotated[int, Meta(ge=-(2**62), le=2**62)]
RunId = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.\-]{1,64}$")]


class Message(Struct, tag_field="type", forbid_unknown_fields=False, kw_only=True):
    """Base of all messages: the run they belong to, and the simulated time they describe."""

    run: RunId
    tick: Tick
    t_ns: Nanos


class _Kinematics(Message):
    """The state of robot ``id`` at ``tick``: what the world knows and the robot broadcasts."""

    id: RobotId
    x: float
    y: float
    theta: float  # continuous, never wrapped [rad]
    v: float
    w: float


class Odometry(_Kinematics, tag="odom"):
    """World -> robot ``id``: its own true state at ``tick`` (what its wheel odometry and IMU give).

    ``u``/``tau`` are the commands applied over the step that led here, after actuator limits;
    ``u_clipped``/``tau_clipped`` say a limit cut them. ``beta_count`` projection agents for this
    tick were published on the robot's ``beta`` key just before this message.
    """

    u: float = 0.0
    tau: float = 0.0
    u_clipped: bool = False
    tau_clipped: bool = False
    beta_count: Annotated[int, Meta(ge=0, le=1000)] = 0


class RobotState(_Kinematics, tag="state"):
    """Robot ``id`` -> the robots in range: its state at ``tick``, on the key of its grid cell."""

    sent_ns: Nanos = 0  # wall clock at send, for message age at use


class ProjectionAgent(Struct, kw_only=True):
    """One obstacle's projection (beta-)agent for one robot (see agent.control.project_on_circle)."""

    obstacle: Annotated[int, Meta(ge=0, le=100_000)]
    x: float
    y: float
    vx: float
    vy: float
    v: float
    theta: float
    theta_dot: float
    theta_ddot: float
    distance: float  # robot to obstacle surface [m]


class ProjectionAgents(Message, tag="beta"):
    """World -> robot ``id``: the projection agents of the obstacles it senses at ``tick``."""

    id: RobotId
    agents: list[ProjectionAgent]


class Command(Message, tag="cmd"):
    """Robot ``id`` -> world: the commands computed from odometry ``tick``.

    ``neighbours`` are the robots whose states the laws used (the hysteresis graph's N_i), with
    the ``neighbour_ticks`` of those states; ``sensing`` lists the obstacles whose agents were used.
    """

    id: RobotId
    u: float
    tau: float
    neighbours: list[RobotId] = []
    neighbour_ticks: list[Tick] = []
    obstacles: list[Annotated[int, Meta(ge=0)]] = []
    theta_ref: float = 0.0
    compute_ns: Nanos = 0  # wall time spent in the laws
    sent_ns: Nanos = 0
    seq: Tick = 0  # the robot's own control-loop count (realtime); = tick in lockstep


class RxLog(Message, tag="rx"):
    """Robot ``id``: every robot-state message it took in while computing ``tick`` (for loss/age stats)."""

    id: RobotId
    senders: list[RobotId] = []
    sender_ticks: list[Tick] = []
    age_ns: list[Nanos] = []  # receive wall time minus sent_ns


class Graph(Message, tag="graph"):
    """World: the directed edges (src -> dst: dst in N_src) of the commands applied at ``tick``."""

    src: list[RobotId] = []
    dst: list[RobotId] = []


class WorldStatus(Message, tag="status"):
    """World: where the run is. ``state`` goes waiting -> running -> done (or aborted)."""

    state: Literal["waiting", "running", "done", "aborted"]
    ticks: Tick  # total ticks of the run
    alive: list[RobotId] = []
    wall_ns: Nanos = 0
    reason: str = ""


class Health(Message, tag="health"):
    """Any node: its counters (drops by reason, deadlines, messages) published now and then and at exit."""

    node: str
    counters: dict[str, int] = {}


AnyMessage = Union[Odometry, RobotState, ProjectionAgents, Command, RxLog, Graph, WorldStatus, Health]
MESSAGE_TYPES: tuple[type[Message], ...] = (Odometry, RobotState, ProjectionAgents, Command, RxLog, Graph, WorldStatus, Health)

_encoder = msgspec.json.Encoder()


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def decoder() -> msgspec.json.Decoder:
    """A typed decoder of any zflock message; build one per node at start-up."""
    return msgspec.json.Decoder(AnyMessage)


_FLOAT_FIELDS = {
    t: tuple(f for f, typ in zip(t.__struct_fields__, msgspec.structs.fields(t)) if typ.type is float)
    for t in MESSAGE_TYPES
}


def decode(dec: msgspec.json.Decoder, payload: bytes | bytearray | memoryview, *, run: str, robots: int | None = None) -> Message:
    """Decode and validate one payload: right run, finite numbers, ids below ``robots``.

    Raises ProtocolError with the reason; the caller counts and logs it.
    """
    try:
        msg = dec.decode(payload)
    except msgspec.ValidationError as exc:
        raise ProtocolError(f"invalid: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"malformed: {exc}") from None
    if msg.run != run:
        raise ProtocolError(f"wrong run {msg.run!r} (this run is {run!r})")
    for name in _FLOAT_FIELDS[type(msg)]:
        if not math.isfinite(getattr(msg, name)):  # JSON has no NaN, but 1e999 decodes to inf
            raise ProtocolError(f"non-finite {type(msg).__name__}.{name}")
    if robots is not None:
        rid = getattr(msg, "id", None)
        if rid is not None and rid >= robots:
            raise ProtocolError(f"robot id {rid} outside 0..{robots - 1}")
    if isinstance(msg, Command) and len(msg.neighbours) != len(msg.neighbour_ticks):
        raise ProtocolError("cmd: neighbours and neighbour_ticks differ in length")
    if isinstance(msg, Graph) and len(msg.src) != len(msg.dst):
        raise ProtocolError("graph: src and dst differ in length")
    if isinstance(msg, RxLog) and not len(msg.senders) == len(msg.sender_ticks) == len(msg.age_ns):
        raise ProtocolError("rx: senders, sender_ticks and age_ns differ in length")
    if isinstance(msg, ProjectionAgents):
        for a in msg.agents:
            if not all(math.isfinite(getattr(a, f)) for f in _AGENT_FLOATS):
                raise ProtocolError("beta: non-finite projection agent")
    return msg


_AGENT_FLOATS = tuple(f for f in ProjectionAgent.__struct_fields__ if f != "obstacle")


def json_schema(msg_type: type[Message]) -> dict:
    """JSON Schema of one message type (for MCAP channels; Foxglove reads jsonschema)."""
    return msgspec.json.schema(msg_type)
