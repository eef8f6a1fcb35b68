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
    "cmd rx length mismatch": protocol.encode(
        protocol.Command(run=RUN, tick=1, t_ns=1, id=0, u=0, tau=0, rx_senders=[1, 2], rx_sender_ticks=[0, 0], rx_age_ns=[5])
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
def test_arbitrary_bytes_are_refused_as_malformed(payload: bytes) -> None:
    """Random bytes are (almost) never JSON: they must be refused as ``malformed``, nothing else.
    (The structured fuzz below is what reaches the checks after the JSON parser.)"""
    dec = protocol.decoder()
    with pytest.raises(ProtocolError) as info:
        protocol.decode(dec, payload, run=RUN, robots=10)
    assert info.value.reason in ("malformed", "invalid"), f"{payload!r}: {info.value.reason} ({info.value})"


# --------------------------------------------------------------------------- structured fuzz: one field broken at a time
#
# A valid message of every type (hypothesis draws its field values), encoded, then exactly one
# thing broken; decode and Intake.take must refuse it with the reason of the check that rule
# belongs to. Parametrised over (type, breaker) so that every check of decode and Intake is
# reached on every type it applies to (not left to chance: random bytes almost never parse).
# Each breaker names the mutant of protocol.py it kills, e.g. ``non_finite`` dies if the float
# loop is skipped, ``inconsistent-*`` if a _check_* is dropped from _CHECKS.

ROBOTS = 10
_ids = st.integers(0, ROBOTS - 1)
_ticks = st.integers(0, 10**9)
_nanos = st.integers(-(10**15), 10**15)
_fl = st.floats(-1e6, 1e6, allow_nan=False)
_chunk = st.from_regex(r"[A-Za-z0-9_\-]{1,16}", fullmatch=True)


def _lists(n: int, *elements):
    """n-tuples of equal-length lists (the paired fields of cmd, rx, graph)."""
    return st.integers(0, 4).flatmap(lambda k: st.tuples(*(st.lists(e, min_size=k, max_size=k) for e in elements[:n])))


def _head(**kw):
    return dict(run=RUN, tick=kw.pop("tick"), t_ns=kw.pop("t_ns"), **kw)


_kin = dict(tick=_ticks, t_ns=_nanos, id=_ids, x=_fl, y=_fl, theta=_fl, v=_fl, w=_fl)
_agent = st.builds(protocol.ProjectionAgent, obstacle=st.integers(0, 100), **{f: _fl for f in protocol._AGENT_FLOATS})
MESSAGES = {
    "odom": st.builds(lambda **k: protocol.Odometry(**_head(**k)), **_kin, u=_fl, tau=_fl, u_clipped=st.booleans(), tau_clipped=st.booleans(),
                      beta_count=st.integers(0, 1000)),
    "state": st.builds(lambda **k: protocol.RobotState(**_head(**k)), **_kin, sent_ns=_nanos),
    "beta": st.builds(lambda **k: protocol.ProjectionAgents(**_head(**k)), tick=_ticks, t_ns=_nanos, id=_ids, agents=st.lists(_agent, min_size=1, max_size=3)),
    "cmd": st.builds(lambda ls, rx, **k: protocol.Command(**_head(**k), neighbours=ls[0], neighbour_ticks=ls[1], rx_senders=rx[0],
                                                          rx_sender_ticks=rx[1], rx_age_ns=rx[2]), tick=_ticks, t_ns=_nanos, id=_ids,
                     u=_fl, tau=_fl, ls=_lists(2, _ids, _ticks), rx=_lists(3, _ids, _ticks, _nanos), obstacles=st.lists(st.integers(0, 9), max_size=2),
                     theta_ref=_fl, seq=_ticks),
    "rx": st.builds(lambda ls, **k: protocol.RxLog(**_head(**k), senders=ls[0], sender_ticks=ls[1], age_ns=ls[2]), tick=_ticks, t_ns=_nanos, id=_ids,
                    ls=_lists(3, _ids, _ticks, _nanos)),
    "graph": st.builds(lambda ls, **k: protocol.Graph(**_head(**k), src=ls[0], dst=ls[1]), tick=_ticks, t_ns=_nanos, ls=_lists(2, _ids, _ids)),
    "status": st.builds(lambda **k: protocol.WorldStatus(**_head(**k)), tick=_ticks, t_ns=_nanos,
                        state=st.sampled_from(["waiting", "running", "done", "aborted"]), ticks=_ticks, alive=st.lists(_ids, max_size=4),
                        reason=st.text(max_size=20)),
    "health": st.builds(lambda **k: protocol.Health(**_head(**k)), tick=_ticks, t_ns=_nanos, node=_chunk,
                        counters=st.dictionaries(st.text(max_size=10), st.integers(0, 10**6), max_size=3)),
    "scenario": st.builds(lambda **k: protocol.RunSpec(**_head(**k)), tick=_ticks, t_ns=_nanos, scenario=st.text(max_size=40),
                          start=st.lists(st.builds(protocol.Start, id=_ids, x=_fl, y=_fl, theta=_fl, v=_fl, w=_fl), min_size=1, max_size=1)),
}
assert set(MESSAGES) == set(protocol.KIND_TYPES), "a message kind without a generator"
INF = "__inf__"  # a float field set to this string is written as 1e999 (JSON has no inf; msgspec reads 1e999 as inf)


def _key(kind: str, doc: dict) -> str:
    """The key a message of ``kind`` travels on (robot id and node from the message itself)."""
    if kind == "state":
        return keys.state(RUN, (0, -1), doc["id"])
    if kind in ("odom", "beta", "cmd", "rx"):
        return keys.robot_key(RUN, doc["id"], kind)
    if kind == "health":
        return keys.health(RUN, doc["node"])
    return f"{keys.run_prefix(RUN)}/world/{kind}"


def _floats_of(kind: str) -> tuple[str, ...]:
    return protocol._FLOAT_FIELDS[protocol.KIND_TYPES[kind]]


def _set(field: str, value):
    def brk(doc, data):
        doc[field] = value
    return brk


def _nonfinite_top(doc, data):
    doc[data.draw(st.sampled_from(sorted(f for f in doc if isinstance(doc[f], float) and f != "t_ns")), label="field")] = INF


def _nonfinite_nested(list_field: str, fields):
    def brk(doc, data):
        item = data.draw(st.integers(0, len(doc[list_field]) - 1), label="item")
        doc[list_field][item][data.draw(st.sampled_from(fields), label="field")] = INF
    return brk


def _lengthen(field: str):
    def brk(doc, data):
        doc[field].append(0)
    return brk


def _drop_field(doc, data):
    del doc[data.draw(st.sampled_from(["run", "tick", "t_ns"]), label="field")]


def _float_as_string(doc, data):
    f = data.draw(st.sampled_from(sorted(f for f in doc if isinstance(doc[f], float))), label="field")
    doc[f] = str(doc[f])


# breaker name -> (kinds it applies to, how it breaks the JSON document, reason expected)
_WITH_ID = ("odom", "state", "beta", "cmd", "rx")
_WITH_FLOATS = ("odom", "state", "cmd")
BREAKERS = {
    "run of another run": (tuple(MESSAGES), _set("run", "other-run"), "wrong_run"),
    "run not a key chunk": (tuple(MESSAGES), _set("run", "r/1/**"), "invalid"),
    "required field missing": (tuple(MESSAGES), _drop_field, "invalid"),
    "negative tick": (tuple(MESSAGES), _set("tick", -1), "invalid"),
    "t_ns beyond 2**62": (tuple(MESSAGES), _set("t_ns", 2**62 + 1), "invalid"),
    "id negative": (_WITH_ID, _set("id", -1), "invalid"),
    "id beyond the flock": (_WITH_ID, _set("id", ROBOTS), "bad_id"),
    "float field non-finite": (_WITH_FLOATS, _nonfinite_top, "non_finite"),  # msgspec: 1e999 is "Number out of range"
    "float field as a string": (_WITH_FLOATS, _float_as_string, "invalid"),
    "beta agent non-finite": (("beta",), _nonfinite_nested("agents", protocol._AGENT_FLOATS), "non_finite"),
    "beta agent obstacle negative": (("beta",), lambda d, _: d["agents"][0].update(obstacle=-1), "invalid"),
    "spec start non-finite": (("scenario",), _nonfinite_nested("start", protocol._START_FLOATS), "non_finite"),
    "beta_count beyond 1000": (("odom",), _set("beta_count", 1001), "invalid"),
    "cmd neighbours longer": (("cmd",), _lengthen("neighbours"), "inconsistent"),
    "cmd neighbour_ticks longer": (("cmd",), _lengthen("neighbour_ticks"), "inconsistent"),
    "cmd rx_senders longer": (("cmd",), _lengthen("rx_senders"), "inconsistent"),
    "cmd rx_age_ns longer": (("cmd",), _lengthen("rx_age_ns"), "inconsistent"),
    "rx senders longer": (("rx",), _lengthen("senders"), "inconsistent"),
    "rx sender_ticks longer": (("rx",), _lengthen("sender_ticks"), "inconsistent"),
    "rx age_ns longer": (("rx",), _lengthen("age_ns"), "inconsistent"),
    "graph src longer": (("graph",), _lengthen("src"), "inconsistent"),
    "graph dst longer": (("graph",), _lengthen("dst"), "inconsistent"),
    "status state unknown": (("status",), _set("state", "exploded"), "invalid"),
    "unknown tag": (tuple(MESSAGES), _set("type", "launch_missiles"), "invalid"),
}
# Intake names a message of another type on a key by what it is (the key fixes the type).
INTAKE_REASON = {"unknown tag": "wrong_type"}
CASES = [(kind, name) for name, (kinds, _b, _r) in BREAKERS.items() for kind in kinds]


def _payload(doc: dict) -> bytes:
    return msgspec.json.encode(doc).replace(f'"{INF}"'.encode(), b"1e999")


@pytest.mark.parametrize("kind, breaker", CASES, ids=[f"{k}: {b}" for k, b in CASES])
@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_one_broken_field_is_refused_with_its_reason(kind, breaker, data):
    msg = data.draw(MESSAGES[kind], label="valid message")
    key = _key(kind, msgspec.to_builtins(msg))
    good = protocol.encode(msg)
    assert protocol.Intake(RUN, robots=ROBOTS).take(key, good) == msg, f"{kind}: the unbroken message is refused: {good!r}"
    _kinds, brk, reason = BREAKERS[breaker]
    doc = msgspec.json.decode(good)
    brk(doc, data)
    bad = _payload(doc)
    with pytest.raises(ProtocolError) as info:
        protocol.decode(protocol.decoder(), bad, run=RUN, robots=ROBOTS)
    assert info.value.reason == reason, f"decode {kind} with {breaker}: {bad!r} -> {info.value.reason} ({info.value}), expected {reason}"
    with pytest.raises(ProtocolError) as info:
        protocol.Intake(RUN, robots=ROBOTS).take(key, bad)
    got, reason = info.value.reason, INTAKE_REASON.get(breaker, reason)
    assert got == reason, f"Intake.take({key!r}) {kind} with {breaker}: {bad!r} -> {got} ({info.value}), expected {reason}"


def _other_robot_key(kind, doc):
    return _key(kind, {**doc, "id": (doc["id"] + 1) % ROBOTS})


def _other_kind_key(kind, doc):
    other = "cmd" if kind != "cmd" else "odom"
    return _key(other, {"id": doc.get("id", 0), "node": "x"})


KEY_BREAKERS = {  # name -> (kinds, wrong key for a valid message, reason)
    "key of another run": (tuple(MESSAGES), lambda kind, doc: _key(kind, doc).replace(f"/{RUN}/", "/other-run/", 1), "wrong_run"),
    "key of another robot": (_WITH_ID, _other_robot_key, "id_mismatch"),
    "health key of another node": (("health",), lambda kind, doc: keys.health(RUN, doc["node"] + "x"), "id_mismatch"),
    "key of another kind": (tuple(MESSAGES), _other_kind_key, "wrong_type"),
    "key with a signed robot id": (_WITH_ID, lambda kind, doc: _key(kind, doc).replace(f"/{doc['id']}", f"/+{doc['id']}"), "bad_key"),
    "key with an unknown leaf": (tuple(MESSAGES), lambda kind, doc: _key(kind, doc) + "/extra", "bad_key"),
    "key outside zflock/": (tuple(MESSAGES), lambda kind, doc: "other" + _key(kind, doc)[len(keys.ROOT):], "bad_key"),
}
KEY_CASES = [(kind, name) for name, (kinds, _b, _r) in KEY_BREAKERS.items() for kind in kinds]


@pytest.mark.parametrize("kind, breaker", KEY_CASES, ids=[f"{k}: {b}" for k, b in KEY_CASES])
@settings(max_examples=8, deadline=None)
@given(data=st.data())
def test_a_valid_message_on_a_wrong_key_is_refused_with_its_reason(kind, breaker, data):
    msg = data.draw(MESSAGES[kind], label="valid message")
    payload = protocol.encode(msg)
    _kinds, wrong, reason = KEY_BREAKERS[breaker]
    key = wrong(kind, msgspec.to_builtins(msg))
    with pytest.raises(ProtocolError) as info:
        protocol.Intake(RUN, robots=ROBOTS).take(key, payload)
    assert info.value.reason == reason, f"{kind} on {key!r} ({breaker}): {info.value.reason} ({info.value}), expected {reason}"


# JSON cannot carry inf or NaN to the finiteness checks: msgspec refuses 1e999 ("Number out of
# range") before decode sees a value. The checks are a second line for any other decoder (msgspec
# types are shared with MessagePack, which has inf and NaN natively): a real msgspec.msgpack
# Decoder of the same union reaches them. Mutants killed: the float loop skipped in decode,
# ``_check_beta``/``_check_spec`` dropped from _CHECKS, ``isfinite`` negated.
NON_FINITE = {  # name -> (message with one non-finite float)
    "odom x": _odom(x=math.inf),
    "odom tau": _odom(tau=-math.inf),
    "state w": protocol.RobotState(run=RUN, tick=1, t_ns=1, id=0, x=0, y=0, theta=0, v=0, w=math.nan),
    "cmd theta_ref": protocol.Command(run=RUN, tick=1, t_ns=1, id=0, u=0, tau=0, theta_ref=math.inf),
    "beta agent theta_ddot": protocol.ProjectionAgents(run=RUN, tick=1, t_ns=1, id=0, agents=[
        protocol.ProjectionAgent(obstacle=0, x=0, y=0, vx=0, vy=0, v=0, theta=0, theta_dot=0, theta_ddot=math.nan, distance=1)]),
    "beta second agent distance": protocol.ProjectionAgents(run=RUN, tick=1, t_ns=1, id=0, agents=[
        *SAMPLES[2].agents, protocol.ProjectionAgent(obstacle=1, x=0, y=0, vx=0, vy=0, v=0, theta=0, theta_dot=0, theta_ddot=0, distance=math.inf)]),
    "spec start v": protocol.RunSpec(run=RUN, tick=0, t_ns=0, scenario="", start=[protocol.Start(id=0, x=0, y=0, theta=0, v=math.inf, w=0)]),
}


@pytest.mark.parametrize("name", sorted(NON_FINITE))
def test_non_finite_floats_are_refused_by_any_decoder(name):
    msg = NON_FINITE[name]
    dec = msgspec.msgpack.Decoder(protocol.AnyMessage)
    finite = msgspec.msgpack.encode(_odom())
    assert protocol.decode(dec, finite, run=RUN, robots=10) == _odom(), "the msgpack path itself must accept a good message"
    with pytest.raises(ProtocolError) as info:
        protocol.decode(dec, msgspec.msgpack.encode(msg), run=RUN, robots=10)
    assert info.value.reason == "non_finite", f"{name}: {msg!r} -> {info.value.reason} ({info.value})"


def test_an_infinite_float_on_the_wire_is_counted_as_non_finite():
    """msgspec refuses 1e999 as "Number out of range" before decode sees it; that is an infinite
    float on the wire, counted as ``non_finite`` (mutant killed: the reason mapping in decode)."""
    with pytest.raises(ProtocolError) as info:
        protocol.Intake(RUN, robots=10).take(keys.odom(RUN, 2), HOSTILE["infinite x"])
    assert info.value.reason == "non_finite", info.value


def test_the_fuzz_reaches_every_reason():
    """Every reason ProtocolError documents is produced by some case above (so every check is reached)."""
    reasons = {r for _k, _b, r in BREAKERS.values()} | {r for _k, _b, r in KEY_BREAKERS.values()} | {"malformed", "non_finite"}
    assert reasons == {"malformed", "invalid", "wrong_type", "wrong_run", "non_finite", "bad_id", "id_mismatch", "bad_key", "inconsistent"}, reasons


def test_no_robot_count_means_no_id_check_and_no_float_fields_means_no_loop():
    """decode without ``robots`` takes any valid id (the spec service has no flock size yet)."""
    big = _odom(id=10_000_000)
    assert protocol.decode(protocol.decoder(), protocol.encode(big), run=RUN) == big
    assert protocol.Intake(RUN).take(keys.odom(RUN, 7), protocol.encode(_odom(id=7))).id == 7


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
    "beta with an infinite agent": (keys.beta(RUN, 4), HOSTILE["beta non-finite"], "non_finite"),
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


def test_key_errors_name_the_key_and_the_boundaries_hold():
    """Refusals say which key (or run id) was wrong; a robot id has at most 8 digits; a cell that
    only touches the disc is in range (closed disc); world and health keys are their own channels.
    Mutants killed: ValueError(None) in check_run/parse/_robot_chunk, len > 8 -> >= 8, <= r2 -> < r2,
    'and' -> 'or' in channel's health branch."""
    import re

    for bad in ("r/1", ""):
        with pytest.raises(ValueError, match=re.escape(repr(bad))):
            keys.check_run(bad)
    for bad in ("zflock", f"zflock/{RUN}/robot/1/launch", f"zflock/{RUN}/state/0/0/x1", f"zflock/{RUN}/robot/-1/odom"):
        with pytest.raises(ValueError, match=re.escape(repr(bad))):
            keys.parse(bad)
    assert keys.parse(keys.odom(RUN, 12345678)) == keys.KeyInfo(RUN, "odom", 12345678), "8 digits are a robot id"
    assert keys.parse(keys.state(RUN, (0, 0), 99999999)).robot == 99999999
    with pytest.raises(ValueError, match="123456789"):
        keys.parse(keys.odom(RUN, 123456789))
    assert (1, 0) in keys.cells_in_range(0.5, 0.5, 0.5, 1.0) and (1, 1) not in keys.cells_in_range(0.5, 0.5, 0.5, 1.0), "closed disc"
    # cells are half-open ([cx, cx + 1) x [cy, cy + 1)): x = 0 is in cell 0, so cell -1 does not meet the disc
    assert keys.cells_in_range(0.5, 0.5, 0.5, 1.0) == {(0, 0), (1, 0), (0, 1)}
    for key in (keys.graph(RUN), keys.status(RUN), keys.scenario(RUN)):
        assert keys.channel(key) == key, key
    assert keys.everything(RUN) == f"zflock/{RUN}/**" and keys.state_cell(RUN, (-1, 2)) == f"zflock/{RUN}/state/-1/2/*"
    assert keys.alive_node(RUN, "world") == f"zflock/{RUN}/alive/world"


def test_new_run_ids_are_fresh_valid_key_chunks():
    """<name>-<YYYYmmdd>-<HHMMSS>-<6 hex>: the name kept (case too), its unsafe runs of characters
    made '-', cut to 32. Mutants killed: the case folded, strip of other characters, [:33],
    token_hex(4), the date format changed."""
    import re

    a, b = keys.new_run_id("paper free/../x"), keys.new_run_id("paper free/../x")
    assert a != b and keys.check_run(a) == a and a.startswith("paper-free-..-x-"), (a, b)
    assert keys.new_run_id("///").startswith("run-"), keys.new_run_id("///")
    assert re.fullmatch(r"Xray-Paper-\d{8}-\d{6}-[0-9a-f]{6}", keys.new_run_id("Xray Paper")), keys.new_run_id("Xray Paper")
    long = keys.new_run_id("n" * 100)
    assert re.fullmatch("n" * 32 + r"-\d{8}-\d{6}-[0-9a-f]{6}", long), long


def test_messages_of_decode_refusals_name_the_problem():
    """What the drop log shows for each refusal of decode. Mutants killed: the messages replaced by None or changed."""
    cases = [
        (HOSTILE["string for float"], "invalid: "), (HOSTILE["truncated"], "malformed: "),
        (HOSTILE["wrong run"], "wrong run 'other' (this run is 'r-1')"), (HOSTILE["id beyond robots"], "robot id 10 outside 0..9"),
    ]
    for payload, start in cases:
        with pytest.raises(ProtocolError) as info:
            protocol.decode(protocol.decoder(), payload, run=RUN, robots=10)
        assert str(info.value).startswith(start), f"{payload!r}: {info.value}"
    with pytest.raises(ProtocolError, match=r"^non-finite Odometry\.x$"):
        protocol.decode(msgspec.msgpack.Decoder(protocol.AnyMessage), msgspec.msgpack.encode(NON_FINITE["odom x"]), run=RUN)


def test_messages_of_intake_refusals_name_the_key():
    """What the drop log shows for each refusal of Intake.take: the key and what is wrong with it.
    Mutants killed: the messages replaced by None or changed."""
    intake = protocol.Intake(RUN, robots=10)
    health = protocol.encode(SAMPLES[7])
    cases = [
        (f"zflock/{RUN}/robot/2/launch", protocol.encode(_odom()), f"'zflock/{RUN}/robot/2/launch' is not a zflock data key"),
        (keys.odom("elsewhere", 2), protocol.encode(_odom()), "key 'zflock/elsewhere/robot/2/odom' is not of run 'r-1'"),
        (keys.cmd(RUN, 2), protocol.encode(_odom()), f"{keys.cmd(RUN, 2)}: a 'odom' message on a cmd key"),
        (keys.odom(RUN, 3), protocol.encode(_odom()), f"{keys.odom(RUN, 3)} carries robot id 2"),
        (keys.health(RUN, "world"), health, f"{keys.health(RUN, 'world')} carries node 'robot-1'"),
    ]
    for key, payload, message in cases:
        with pytest.raises(ProtocolError) as info:
            intake.take(key, payload)
        assert str(info.value) == message, f"{key}: {info.value!s} != {message}"


def test_messages_of_refusals_say_what_was_inconsistent():
    """The drop log shows ProtocolError's message: it names the message kind and the rule. Mutants
    killed: the messages of the _check_*s replaced (None, changed text)."""
    for payload, kind in ((HOSTILE["cmd length mismatch"], "cmd"), (HOSTILE["graph length mismatch"], "graph"), (HOSTILE["rx length mismatch"], "rx")):
        with pytest.raises(ProtocolError) as info:
            protocol.decode(protocol.decoder(), payload, run=RUN, robots=10)
        assert str(info.value).startswith(f"{kind}: ") and str(info.value).endswith("differ in length"), info.value
    dec = msgspec.msgpack.Decoder(protocol.AnyMessage)
    for name, kind in (("beta agent theta_ddot", "beta: non-finite projection agent"), ("spec start v", "spec: non-finite start")):
        with pytest.raises(ProtocolError) as info:
            protocol.decode(dec, msgspec.msgpack.encode(NON_FINITE[name]), run=RUN)
        assert str(info.value) == kind, info.value


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "nan", "inf"])
def test_json_cannot_carry_nan_or_infinity_literals(literal):
    """Why the JSON path of ``decode`` skips the per-field finiteness loop: msgspec's JSON decoder
    refuses these literals itself. If a msgspec upgrade accepted them, this fails (and the loop must
    come back for JSON)."""
    good = protocol.encode(_odom())
    bad = good.replace(b'"x":', b'"x":' + literal.encode() + b',"_x":', 1)
    assert bad != good, good
    with pytest.raises(ProtocolError) as info:
        protocol.Intake(RUN, robots=10).take(keys.odom(RUN, 0), bad)
    assert info.value.reason in ("malformed", "non_finite"), f"x = {literal}: {info.value.reason} ({info.value})"
