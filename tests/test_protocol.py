"""The wire protocol: round trips, validation of hostile input, schema evolution, key space."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from zflock import keys, protocol
from zflock.errors import ProtocolError

RUN = "r-1"


def _odom(**kw) -> protocol.Odometry:
    base = dict(run=RUN, tick=3, t_ns=30_000_000, id=2, x=1.5, y=-2.25, theta=7.0, v=0.3, w=-0.1)
    base.update(kw)
    return protocol.Odometry(**base)


SAMPLES = [
    _odom(),
    protocol.RobotState(run=RUN, tick=1, t_ns=1, id=0, x=1e-300, y=-1e300, theta=-50.0, v=0.0, w=0.0, sent_ns=5),
    protocol.ProjectionAgents(
        run=RUN,
        tick=2,
        t_ns=2,
        id=4,
        agents=[protocol.ProjectionAgent(obstacle=0, x=1, y=2, vx=3, vy=4, v=5, theta=6, theta_dot=7, theta_ddot=8, distance=9)],
    ),
    protocol.Command(run=RUN, tick=5, t_ns=5, id=1, u=0.1, tau=-0.2, neighbours=[0, 3], neighbour_ticks=[4, 4], obstacles=[0]),
    protocol.RxLog(run=RUN, tick=5, t_ns=5, id=1, senders=[0], sender_ticks=[4], age_ns=[1000]),
    protocol.Graph(run=RUN, tick=5, t_ns=5, src=[0, 1], dst=[1, 0]),
    protocol.WorldStatus(run=RUN, tick=0, t_ns=0, state="running", ticks=100, alive=[0, 1]),
    protocol.Health(run=RUN, tick=0, t_ns=0, node="robot-1", counters={"drop.malformed": 2}),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg: protocol.Message) -> None:
    dec = protocol.decoder()
    back = protocol.decode(dec, protocol.encode(msg), run=RUN, robots=10)
    assert back == msg, f"{msg!r} came back as {back!r}"


@given(st.floats(allow_nan=False, allow_infinity=False))
@settings(max_examples=200, deadline=None)
def test_floats_survive_json_bit_for_bit(x: float) -> None:
    dec = protocol.decoder()
    back = protocol.decode(dec, protocol.encode(_odom(x=x)), run=RUN)
    assert back.x == x and math.copysign(1, back.x) == math.copysign(1, x), f"x={x!r} became {back.x!r}"


HOSTILE = {
    "truncated": b'{"type":"odom","run":"r-1"',
    "not json": b"\xff\xfe\x00garbage",
    "unknown tag": b'{"type":"launch_missiles","run":"r-1","tick":0,"t_ns":0}',
    "wrong run": protocol.encode(_odom(run="other")),
    "negative id": protocol.encode(_odom()).replace(b'"id":2', b'"id":-1'),
    "id beyond robots": protocol.encode(_odom(id=10)),
    "infinite x": protocol.encode(_odom()).replace(b'"x":1.5', b'"x":1e999'),
    "NaN as null": protocol.encode(_odom()).replace(b'"x":1.5', b'"x":null'),
    "string for float": protocol.encode(_odom()).replace(b'"x":1.5', b'"x":"1.5"'),
    "bad run id chars": protocol.encode(_odom()).replace(b'"run":"r-1"', b'"run":"r/1/**"'),
    "negative tick": protocol.encode(_odom()).replace(b'"tick":3', b'"tick":-3'),
    "cmd length mismatch": protocol.encode(
        protocol.Command(run=RUN, tick=1, t_ns=1, id=0, u=0, tau=0, neighbours=[1, 2], neighbour_ticks=[0])
    ),
    "graph length mismatch": protocol.encode(protocol.Graph(run=RUN, tick=1, t_ns=1, src=[1, 2], dst=[0])),
    "rx length mismatch": protocol.encode(protocol.RxLog(run=RUN, tick=1, t_ns=1, id=0, senders=[1], sender_ticks=[], age_ns=[])),
    "beta non-finite": protocol.encode(SAMPLES[2]).replace(b'"theta_dot":7', b'"theta_dot":-1e999'),
    "empty": b"",
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_payloads_raise_protocol_error(name: str) -> None:
    dec = protocol.decoder()
    with pytest.raises(ProtocolError):
        protocol.decode(dec, HOSTILE[name], run=RUN, robots=10)


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_arbitrary_bytes_never_escape_as_other_errors(payload: bytes) -> None:
    dec = protocol.decoder()
    try:
        protocol.decode(dec, payload, run=RUN, robots=10)
    except ProtocolError:
        pass


def test_schema_evolution_old_and_new_peers_interoperate() -> None:
    """Appending a field with a default is the only allowed change: old payloads decode, new fields are ignored by old readers."""

    class OdometryV2(protocol.Odometry, tag="odom"):
        battery: float = 1.0

    new_payload = msgspec.json.encode(OdometryV2(**msgspec.structs.asdict(_odom()), battery=0.5))
    old = protocol.decode(protocol.decoder(), new_payload, run=RUN)
    assert old == _odom(), f"old reader saw {old!r}"
    new = msgspec.json.decode(protocol.encode(_odom()), type=OdometryV2)
    assert new.battery == 1.0 and new.x == 1.5, f"new reader saw {new!r}"


def test_every_message_type_has_a_json_schema_with_its_tag() -> None:
    for t in protocol.MESSAGE_TYPES:
        schema = protocol.json_schema(t)
        body = schema["$defs"][t.__name__]
        assert body["properties"]["type"]["enum"] == [t.__struct_config__.tag], f"{t.__name__}: {body['properties']['type']}"


def test_key_builders_and_channels() -> None:
    k = keys.state(RUN, (-3, 4), 12)
    assert k == "zflock/r-1/state/-3/4/12", k
    assert keys.channel(k) == "zflock/r-1/state/*/*/*"
    assert keys.robot_id_from_key(k) == 12
    for build in (keys.odom, keys.cmd, keys.beta, keys.rx):
        key = build(RUN, 7)
        assert keys.robot_id_from_key(key) == 7, key
        assert keys.channel(key) == key.replace("/7/", "/*/"), key
    assert keys.robot_id_from_key(keys.alive_robot(RUN, 9)) == 9
    assert keys.channel(keys.health(RUN, "robot-3")) == "zflock/r-1/health/*"
    for bad in ("", "a/b", "x*", "$y", "a?b", "a#b", "z" * 65):
        with pytest.raises(ValueError):
            keys.check_run(bad)


@given(
    st.floats(-100, 100),
    st.floats(-100, 100),
    st.floats(0.1, 20),
    st.floats(0.5, 10),
    st.floats(0, 2 * math.pi),
    st.floats(0, 1),
)
@settings(max_examples=300, deadline=None)
def test_cells_in_range_cover_the_disc_and_nothing_far(x, y, radius, cell, ang, frac) -> None:
    cells = keys.cells_in_range(x, y, radius, cell)
    px, py = x + frac * radius * math.cos(ang), y + frac * radius * math.sin(ang)
    assert keys.cell_of(px, py, cell) in cells, f"point {px, py} within {radius} of {x, y} has cell outside {sorted(cells)}"
    for cx, cy in cells:
        nx = min(max(x, cx * cell), (cx + 1) * cell)
        ny = min(max(y, cy * cell), (cy + 1) * cell)
        assert math.hypot(nx - x, ny - y) <= radius + 1e-9, f"cell {cx, cy} is farther than {radius} from {x, y}"


# --------------------------------------------------------------------------- Intake: the one way in


INTAKE_CASES = {  # name -> (key, payload, reason)
    "odom on a cmd key": (keys.cmd(RUN, 2), protocol.encode(_odom()), "wrong_type"),
    "key names robot 3, message robot 2": (keys.odom(RUN, 3), protocol.encode(_odom()), "id_mismatch"),
    "key of another run": (keys.odom("elsewhere", 2), protocol.encode(_odom()), "wrong_run"),
    "message of another run": (keys.odom(RUN, 2), protocol.encode(_odom(run="elsewhere")), "wrong_run"),
    "not a data key": (f"zflock/{RUN}/robot/2/launch", protocol.encode(_odom()), "bad_key"),
    "robot id not a number": (f"zflock/{RUN}/robot/-2/odom", protocol.encode(_odom()), "bad_key"),
    "health of another node": (keys.health(RUN, "world"), protocol.encode(SAMPLES[7]), "id_mismatch"),
    "id beyond the flock": (keys.odom(RUN, 12), protocol.encode(_odom(id=12)), "bad_id"),
    "garbage": (keys.odom(RUN, 2), b"\xff garbage", "malformed"),
    "lists of unequal length": (keys.graph(RUN), HOSTILE["graph length mismatch"], "inconsistent"),
    "beta with an infinite agent": (keys.beta(RUN, 4), HOSTILE["beta non-finite"], "invalid"),
}


@pytest.mark.parametrize("name", sorted(INTAKE_CASES))
def test_intake_refuses_with_the_reason(name: str) -> None:
    key, payload, reason = INTAKE_CASES[name]
    with pytest.raises(ProtocolError) as info:
        protocol.Intake(RUN, robots=10).take(key, payload)
    assert info.value.reason == reason, f"{name}: {key} {payload[:80]!r} -> {info.value.reason} ({info.value}), expected {reason}"


def _key_of(msg: protocol.Message) -> str:
    return {
        protocol.Odometry: lambda m: keys.odom(RUN, m.id), protocol.RobotState: lambda m: keys.state(RUN, (0, 0), m.id),
        protocol.ProjectionAgents: lambda m: keys.beta(RUN, m.id), protocol.Command: lambda m: keys.cmd(RUN, m.id),
        protocol.RxLog: lambda m: keys.rx(RUN, m.id), protocol.Graph: lambda m: keys.graph(RUN),
        protocol.WorldStatus: lambda m: keys.status(RUN), protocol.Health: lambda m: keys.health(RUN, m.node),
        protocol.RunSpec: lambda m: keys.scenario(RUN),
    }[type(msg)](msg)


SPEC = protocol.RunSpec(run=RUN, tick=0, t_ns=0, scenario="seed = 1\n", start=[protocol.Start(id=3, x=1, y=2, theta=3, v=4, w=5)])


@pytest.mark.parametrize("msg", [*SAMPLES, SPEC], ids=lambda m: type(m).__name__)
def test_intake_takes_every_message_on_its_own_key(msg: protocol.Message) -> None:
    key = _key_of(msg)
    assert protocol.Intake(RUN, robots=10).take(key, protocol.encode(msg)) == msg, key
    assert set(protocol.KIND_TYPES.values()) == set(protocol.MESSAGE_TYPES), "a message type no key carries"


def test_key_parse_round_trips_every_builder() -> None:
    assert keys.parse(keys.state(RUN, (-3, 4), 12)) == keys.KeyInfo(RUN, "state", 12)
    assert keys.parse(keys.cmd(RUN, 7)) == keys.KeyInfo(RUN, "cmd", 7)
    assert keys.parse(keys.scenario(RUN)) == keys.KeyInfo(RUN, "scenario", None)
    assert keys.parse(keys.health(RUN, "robot3")) == keys.KeyInfo(RUN, "health", None, "robot3")
    for bad in ("zflock", f"zflock/{RUN}", f"zflock/{RUN}/robot/1", f"zflock/{RUN}/state/0/0/x", f"other/{RUN}/world/graph",
                f"zflock/{RUN}/robot/123456789/odom", f"zflock/{RUN}/alive/robot/1"):
        with pytest.raises(ValueError):
            keys.parse(bad)
