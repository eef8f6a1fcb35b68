"""The wire protocol: every message any zflock node sends, as msgspec Structs in one tagged union.

Encoding is JSON (msgspec), so the recorder can store a sample's bytes as they travelled and
Foxglove can display them with the JSON Schemas generated from these Structs. Time is integer
nanoseconds everywhere (``*_ns``); simulated time is ``t_ns``, wall-clock (``time.time_ns``)
stamps are ``wall_ns``/``sent_ns``. Ids are 0-based robot indices.

Evolve a message only by appending fields with defaults (msgspec's schema-evolution rules), so
that old recordings still decode.

The one way in: every node builds one ``Intake`` at start-up and passes every sample through
``Intake.take(key, payload)``. The key says which message type may arrive on it (``keys.parse``)
and that type's own decoder is used; then the run, finiteness, ids and the key's robot id are
checked. Anything else raises ``ProtocolError`` with a ``reason`` for the node to count and log,
never to crash on. A payload longer than its kind can be (``payload_limit``) is refused as
``too_large`` before any decoding. Physical plausibility (arena, speeds, a sender's consistency
with its previous state, tick windows) is ``zflock.nodes.plausibility``, which needs the scenario.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, NoReturn, Union

import msgspec
from msgspec import Meta, Struct

from zflock import keys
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
    the ``neighbour_ticks`` of those states; ``obstacles`` lists the obstacles whose agents were used.
    ``rx_*``: every robot-state message taken in since the last command, in delivery order (the
    sender, its tick, its age at delivery: receive wall time minus ``sent_ns``), for the analysis'
    loss, delay and reordering per link; the ``RxLog`` message of older recordings, folded in here
    (one put and one recorded message less per control step).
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
    rx_senders: list[RobotId] = []
    rx_sender_ticks: list[Tick] = []
    rx_age_ns: list[Nanos] = []


class RxLog(Message, tag="rx"):
    """Robot ``id``: the states it took in for ``tick``; older recordings' (now ``Command.rx_*``), still read."""

    id: RobotId
    senders: list[RobotId] = []
    sender_ticks: list[Tick] = []
    age_ns: list[Nanos] = []  # receive wall time minus sent_ns


class Graph(Message, tag="graph"):
    """World: the directed edges (src -> dst: dst in N_src) of the commands applied at ``tick``.

    ``braked``: the robots (ascending) with no fresh command at ``tick``, to which the world
    applied its braking command instead (``world.physics.braking_commands``).
    """

    src: list[RobotId] = []
    dst: list[RobotId] = []
    braked: list[RobotId] = []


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


class Start(Struct, kw_only=True):
    """Robot ``id``'s kinematic state (x, y, theta, v, w), e.g. where it is when it (re)joins."""

    id: RobotId
    x: float
    y: float
    theta: float
    v: float
    w: float


class RunSpec(Message, tag="spec"):
    """World -> whoever asks on ``world/scenario``: the run's full scenario as TOML (``config.to_toml``).

    Asked with ``?id=I`` it also carries ``start``: robot I's true state now (X_0 before the run
    starts), so a robot subscribes where it is before it says it is alive. (A list of at most one,
    not an optional field: Foxglove's JSON Schema reader wants a "type" on every field.)
    """

    scenario: str
    mode: str = "lockstep"
    start: list[Start] = []


AnyMessage = Union[Odometry, RobotState, ProjectionAgents, Command, RxLog, Graph, WorldStatus, Health, RunSpec]
MESSAGE_TYPES: tuple[type[Message], ...] = (Odometry, RobotState, ProjectionAgents, Command, RxLog, Graph, WorldStatus, Health, RunSpec)
# The type each kind of key (``keys.parse(key).kind``) carries.
KIND_TYPES: dict[str, type[Message]] = {
    "odom": Odometry, "state": RobotState, "beta": ProjectionAgents, "cmd": Command, "rx": RxLog,
    "graph": Graph, "status": WorldStatus, "health": Health, "scenario": RunSpec,
}

_encoder = msgspec.json.Encoder()


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def decoder(msg_type: type = AnyMessage) -> msgspec.json.Decoder:
    """A typed decoder of ``msg_type`` (default: any zflock message); build them once, at start-up."""
    return msgspec.json.Decoder(msg_type)


_FLOAT_FIELDS = {
    t: tuple(f for f, typ in zip(t.__struct_fields__, msgspec.structs.fields(t)) if typ.type is float)
    for t in MESSAGE_TYPES
}


def decode(dec: msgspec.json.Decoder, payload: bytes | bytearray | memoryview, *, run: str, robots: int | None = None) -> Message:
    """Decode and validate one payload: right run, finite numbers, ids below ``robots``.

    Raises ProtocolError with the reason; the caller counts and logs it. ``Intake.take`` is the
    way in for samples off Zenoh (it also checks the key); this is for payloads without a key.
    """
    try:
        msg = dec.decode(payload)
    except msgspec.ValidationError as exc:
        # msgspec refuses a number beyond a double's range (1e999, i.e. inf on the wire) itself
        reason = "non_finite" if str(exc).startswith("Number out of range") else "invalid"
        raise ProtocolError(f"{reason}: {exc}", reason) from None
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"malformed: {exc}", "malformed") from None
    _check_run(msg, run)
    # JSON cannot carry inf or NaN (msgspec refuses the literals as malformed, 1e999 as out of
    # range above), so only other decoders (msgpack) pay for the per-field check.
    if not isinstance(dec, msgspec.json.Decoder):
        for name in _FLOAT_FIELDS[type(msg)]:
            if not math.isfinite(getattr(msg, name)):
                raise ProtocolError(f"non-finite {type(msg).__name__}.{name}", "non_finite")
    _check_ids(msg, robots)
    return msg


def _check_run(msg: Message, run: str) -> None:
    if msg.run != run:
        raise ProtocolError(f"wrong run {msg.run!r} (this run is {run!r})", "wrong_run")


def _check_ids(msg: Message, robots: int | None) -> None:
    """``decode``'s last checks: the message's robot id below ``robots``, and its type's own."""
    if robots is not None:
        rid = getattr(msg, "id", None)
        if rid is not None and rid >= robots:
            raise ProtocolError(f"robot id {rid} outside 0..{robots - 1}", "bad_id")
    check = _CHECKS.get(type(msg))
    if check is not None:
        check(msg)


def _check_cmd(msg: Command) -> None:
    if len(msg.neighbours) != len(msg.neighbour_ticks):
        raise ProtocolError("cmd: neighbours and neighbour_ticks differ in length", "inconsistent")
    if not len(msg.rx_senders) == len(msg.rx_sender_ticks) == len(msg.rx_age_ns):
        raise ProtocolError("cmd: rx_senders, rx_sender_ticks and rx_age_ns differ in length", "inconsistent")


def _check_graph(msg: Graph) -> None:
    if len(msg.src) != len(msg.dst):
        raise ProtocolError("graph: src and dst differ in length", "inconsistent")
    if len(msg.braked) > len(set(msg.braked)):
        raise ProtocolError("graph: a robot braked twice", "inconsistent")


def _check_rx(msg: RxLog) -> None:
    if not len(msg.senders) == len(msg.sender_ticks) == len(msg.age_ns):
        raise ProtocolError("rx: senders, sender_ticks and age_ns differ in length", "inconsistent")


def _check_beta(msg: ProjectionAgents) -> None:
    for a in msg.agents:
        if not all(math.isfinite(getattr(a, f)) for f in _AGENT_FLOATS):
            raise ProtocolError("beta: non-finite projection agent", "non_finite")


def _check_spec(msg: RunSpec) -> None:
    for s in msg.start:
        if not all(math.isfinite(getattr(s, f)) for f in _START_FLOATS):
            raise ProtocolError("spec: non-finite start", "non_finite")


_CHECKS = {Command: _check_cmd, Graph: _check_graph, RxLog: _check_rx, ProjectionAgents: _check_beta, RunSpec: _check_spec}


BASE_PAYLOAD = 64 * 1024  # every message's fixed part fits many times over
MAX_GRAPH_PAYLOAD = 256 << 20
KEY_CACHE = 4096  # Intake: parsed keys kept


def payload_limit(kind: str, robots: int | None, obstacles: int = 0) -> int:
    """The longest payload a message of ``kind`` can be in a run of ``robots`` robots [bytes].

    Generous (a few times the longest honest message: ~25 B per id and tick in lists, ~260 B per
    projection agent, per-sender drop counters in health) yet far below what makes a node copy,
    parse or hold megabytes a stranger sent.
    """
    n = 10_000 if robots is None else robots
    if kind == "graph":  # every directed edge: n (n - 1) at most
        return min(BASE_PAYLOAD + 32 * n * n, MAX_GRAPH_PAYLOAD)
    if kind == "beta":
        return BASE_PAYLOAD + 512 * obstacles
    if kind == "rx":  # realtime: several states per neighbour between two commands
        return BASE_PAYLOAD + 256 * n
    return BASE_PAYLOAD + 256 * n  # cmd and status lists, health counters, the scenario's explicit starts


class Intake:
    """One node's way in for samples off Zenoh: a decoder per key kind, built once at start-up.

    ``take(key, payload)`` returns the message the key's kind carries, checked like ``decode``
    plus: the payload is not longer than its kind can be (before decoding), the key is of this
    run, and the robot id the key names is the message's ``id`` (a health message's ``node`` is
    its key's). Raises ProtocolError; ``reason`` says which rule broke. Not thread-safe (msgspec
    decoders are not): one Intake per thread that decodes.
    """

    def __init__(self, run: str, robots: int | None = None, obstacles: int = 0) -> None:
        self.run = keys.check_run(run)
        self.robots = robots
        self._decoders = {kind: decoder(t) for kind, t in KIND_TYPES.items()}
        self.limits = {kind: payload_limit(kind, robots, obstacles) for kind in KIND_TYPES}
        # Per kind what take needs, in one lookup: decoder, payload limit, whether its type has an id, its own check.
        self._kinds = {
            kind: (self._decoders[kind], self.limits[kind], "id" in t.__struct_fields__, _CHECKS.get(t)) for kind, t in KIND_TYPES.items()
        }
        # Keys seen, parsed and of this run (a robot hears the same few dozen keys tick after tick);
        # bounded: a flood of distinct keys only empties it now and then.
        self._keys: dict[str, keys.KeyInfo] = {}

    def _key(self, key: str) -> keys.KeyInfo:
        try:
            info = keys.parse(key)
        except ValueError as exc:
            raise ProtocolError(str(exc)[:200], "bad_key") from None
        if info.run != self.run:
            raise ProtocolError(f"key {key[:200]!r} is not of run {self.run!r}", "wrong_run")
        if len(self._keys) >= KEY_CACHE:
            self._keys.clear()
        self._keys[key] = info
        return info

    def take(self, key: str, payload: bytes | bytearray | memoryview) -> Message:
        info = self._keys.get(key) or self._key(key)
        kind = info.kind
        dec, limit, has_id, check = self._kinds[kind]
        if len(payload) > limit:
            raise ProtocolError(f"{key}: {len(payload)} B, a {kind} message is at most {limit} B", "too_large")
        try:
            msg = dec.decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError):
            msg = None
        if msg is None:
            self._refuse(key, kind, payload)
        # decode's checks, in its order (its decoders are JSON ones: no inf or NaN to look for)
        if msg.run != self.run:
            _check_run(msg, self.run)
        if has_id and self.robots is not None and msg.id >= self.robots:
            _check_ids(msg, self.robots)
        if check is not None:
            check(msg)
        if info.robot is not None and msg.id != info.robot:
            raise ProtocolError(f"{key} carries robot id {msg.id}", "id_mismatch")
        if info.node is not None and msg.node != info.node:
            raise ProtocolError(f"{key} carries node {msg.node!r}", "id_mismatch")
        return msg

    def _refuse(self, key: str, kind: str, payload: bytes | bytearray | memoryview) -> NoReturn:
        """Why ``payload`` failed to decode: ``decode``'s reason, or ``wrong_type``."""
        try:
            decode(self._decoders[kind], payload, run=self.run, robots=self.robots)
        except ProtocolError as exc:
            if exc.reason == "invalid" and _tag(payload) not in (None, KIND_TYPES[kind].__struct_config__.tag):
                raise ProtocolError(f"{key}: a {_tag(payload)!r} message on a {kind} key", "wrong_type") from None
            raise
        raise ProtocolError(f"{key}: undecodable", "malformed")  # not reached: it failed to decode once


_tag_decoder = msgspec.json.Decoder(dict[str, object])


def _tag(payload: bytes | bytearray | memoryview) -> object:
    """The ``type`` of a payload that failed validation (only to name a wrong-type drop)."""
    try:
        return _tag_decoder.decode(payload).get("type")
    except msgspec.DecodeError:
        return None


_AGENT_FLOATS = tuple(f for f in ProjectionAgent.__struct_fields__ if f != "obstacle")
_START_FLOATS = ("x", "y", "theta", "v", "w")


def json_schema(msg_type: type[Message]) -> dict:
    """JSON Schema of one message type (for MCAP channels; Foxglove reads jsonschema)."""
    return msgspec.json.schema(msg_type)
