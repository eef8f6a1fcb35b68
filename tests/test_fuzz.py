"""Property-based fuzzing of every way in: ``Intake.take`` for every key kind (then the plausibility
checks and the stateful screens a node runs next), and the scenario loader.

Inputs are structurally valid messages or scenarios with one thing broken at a time (a field
replaced by an arbitrary JSON value, absurd finite numbers, a field dropped, an unknown field,
bytes cut), on every key kind, plus raw bytes and text. Property: the only exception that ever
escapes is the one the node counts (``ProtocolError`` / ``ScenarioError``); what is accepted is
what its check promises (a taken message is of its key's type and robot; a loaded scenario
round-trips through TOML). The default suite runs a few hundred inputs per test; the slow
suite (``pytest -m slow tests/test_fuzz.py``) runs 100,000 in all. Seeded (derandomized).
"""

from __future__ import annotations

import json
import logging

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from zflock import config, keys, protocol
from zflock.agent.ending import Ending
from zflock.agent.inbox import LockstepInbox, RealtimeInbox, Screen
from zflock.errors import ProtocolError, ScenarioError
from zflock.nodes.plausibility import CommandGate, Plausible
from zflock.nodes.runner import Drops

RUN = "fuzz"
ROBOTS = 15
SCN = config.load_scenario("paper-free")
LOG = logging.getLogger("test_fuzz")
LOG.setLevel(logging.ERROR)
FAST = settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
SLOW = settings(max_examples=25_000, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))

# --------------------------------------------------------------------------- messages

_absurd = st.sampled_from([0, -1, 2**62, 2**63, -(2**63), 2**64, 1e308, -1e308, 1e300, 5e-324, 0.0, -0.0, 1e999, "", "x", True, None, [], {}])
_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8) | _absurd,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=8,
)
_fl = st.floats(-50.0, 50.0, allow_nan=False)
_tick = st.integers(0, SCN.ticks)


def _kin(t: type, i: int, k: int, x: float, y: float, th: float, v: float) -> protocol.Message:
    return t(run=RUN, tick=k, t_ns=round(k * SCN.timing.dt * 1e9), id=i, x=x, y=y, theta=th, v=v, w=v / 2)


def _message(kind: str, i: int, k: int, x: float, y: float, th: float, v: float) -> protocol.Message:
    t_ns = round(k * SCN.timing.dt * 1e9)
    head = dict(run=RUN, tick=k, t_ns=t_ns)
    if kind in ("state", "odom"):
        return _kin(protocol.RobotState if kind == "state" else protocol.Odometry, i, k, x, y, th, v)
    if kind == "cmd":
        return protocol.Command(**head, id=i, u=x, tau=y, neighbours=[(i + 1) % ROBOTS], neighbour_ticks=[max(0, k - 1)], seq=k)
    if kind == "beta":
        a = protocol.ProjectionAgent(obstacle=0, x=x, y=y, vx=v, vy=v, v=v, theta=th, theta_dot=0.0, theta_ddot=0.0, distance=1.0)
        return protocol.ProjectionAgents(**head, id=i, agents=[a])
    if kind == "rx":
        return protocol.RxLog(**head, id=i, senders=[(i + 1) % ROBOTS], sender_ticks=[k], age_ns=[1000])
    if kind == "graph":
        return protocol.Graph(**head, src=[i], dst=[(i + 1) % ROBOTS])
    if kind == "status":
        return protocol.WorldStatus(**head, state="done" if k == SCN.ticks else "running", ticks=SCN.ticks, alive=[i])
    if kind == "health":
        return protocol.Health(**head, node=f"robot{i}", counters={"ticks": k})
    return protocol.RunSpec(**head, scenario="", start=[protocol.Start(id=i, x=x, y=y, theta=th, v=v, w=0.0)])


def _key(kind: str, i: int, x: float, y: float) -> str:
    if kind == "state":
        return keys.state(RUN, keys.cell_of(x, y, SCN.runtime.cell_size), i)
    if kind in ("odom", "beta", "cmd", "rx"):
        return keys.robot_key(RUN, i, kind)
    if kind == "health":
        return keys.health(RUN, f"robot{i}")
    return f"{keys.run_prefix(RUN)}/world/{kind}"


def _break(tree: dict, how: str, field: str, value: object) -> dict:
    if how == "replace":
        tree[field] = value
    elif how == "drop":
        tree.pop(field, None)
    elif how == "unknown":
        tree[f"zz_{field}"] = value
    return tree


@st.composite
def samples(draw):
    """(key, payload, the kind whose type the key carries, whether it must be taken: intact, on its own key)."""
    kind = draw(st.sampled_from(sorted(protocol.KIND_TYPES)))
    on = draw(st.sampled_from(sorted(protocol.KIND_TYPES))) if draw(st.integers(0, 9)) == 0 else kind  # sometimes the wrong key
    i = draw(st.integers(0, ROBOTS - 1))
    x, y, th, v = draw(_fl), draw(_fl), draw(_fl), draw(st.floats(-1.0, 1.0))
    msg = _message(kind, i, draw(_tick), x, y, th, v)
    key_id = draw(st.integers(0, ROBOTS + 2)) if draw(st.booleans()) else i
    key = _key(on, key_id, x, y)
    how = draw(st.sampled_from(["none", "replace", "replace", "drop", "unknown", "cut", "bytes"]))
    if how == "bytes":
        return key, draw(st.binary(max_size=200)), on, False
    raw = protocol.encode(msg)
    if how == "cut":
        return key, raw[: draw(st.integers(0, len(raw)))], on, False
    tree = json.loads(raw)
    field = draw(st.sampled_from(sorted(tree)))
    tree = _break(tree, how, field, draw(_json))
    must = how in ("none", "unknown") and on == kind and (key_id == i or kind in ("graph", "status", "scenario"))
    wire = json.dumps(tree).replace("Infinity", "1e999")  # how an overflowing number travels (JSON has no Infinity)
    return key, wire.encode(), on, must


class Node:
    """What a node runs on a taken message: plausibility and every stateful screen, fed alike."""

    def __init__(self) -> None:
        self.drops = Drops(LOG, interval_s=1e9)
        self.intake = protocol.Intake(RUN, ROBOTS, len(SCN.obstacles))
        self.plausible = Plausible(SCN)
        screen = Screen(SCN, self.drops)
        self.lock = LockstepInbox(self.drops, screen)
        self.real = RealtimeInbox(self.drops, Screen(SCN, self.drops), 500_000_000)
        self.gate = CommandGate(50, 50.0)
        self.ending = Ending(SCN, self.drops)
        self.screen = screen

    def feed(self, key: str, payload: bytes) -> protocol.Message | None:
        try:
            msg = self.intake.take(key, payload)
        except ProtocolError:
            return None
        for step in (self.plausible.check, self._stateful):
            try:
                step(msg)
            except ProtocolError:
                pass
        return msg

    def _stateful(self, msg: protocol.Message) -> None:
        t = type(msg)
        if t is protocol.RobotState:
            self.lock.add(msg, True)
            self.real.add(msg, True)
            self.lock.take(msg.tick + 1)
            self.real.take(msg.t_ns)
        elif t is protocol.Odometry:
            self.screen.odom(msg)
        elif t is protocol.Command:
            self.gate.admit(msg, msg.tick, 0.0)
        elif t is protocol.WorldStatus:
            self.ending.status(msg, msg.tick)


NODE = Node()  # one node for the whole run of a test: its tracks and windows see every input


def _take_property(sample) -> None:
    key, payload, on, must = sample
    msg = NODE.feed(key, payload)  # any exception but ProtocolError fails the test here
    if msg is not None:
        info = keys.parse(key)
        assert type(msg) is protocol.KIND_TYPES[info.kind], f"{key}: took a {type(msg).__name__} from {payload[:200]!r}"
        assert info.robot is None or msg.id == info.robot, f"{key}: took robot {msg.id}'s message from {payload[:200]!r}"
        assert len(payload) <= NODE.intake.limits[on], f"{key}: {len(payload)} B taken"
    assert msg is not None or not must, f"{key}: a valid message refused: {payload[:300]!r}"


@FAST
@given(samples())
def test_intake_and_the_screens_refuse_only_with_a_protocol_error(sample):
    _take_property(sample)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@SLOW
@given(samples())
def test_intake_and_the_screens_fuzzed_slow(sample):
    _take_property(sample)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@SLOW
@given(st.text(max_size=120), st.binary(max_size=300))
def test_any_key_and_bytes_fuzzed_slow(key, payload):
    NODE.feed(key, payload)


def test_an_intact_message_on_its_key_is_taken():
    """The generator's base is valid: without this the fuzz could pass by refusing everything."""
    for kind in protocol.KIND_TYPES:
        msg = _message(kind, 3, 10, 1.0, 2.0, 0.5, 0.3)
        assert type(NODE.intake.take(_key(kind, 3, 1.0, 2.0), protocol.encode(msg))) is type(msg), kind


# --------------------------------------------------------------------------- scenarios

_BASE = msgspec.to_builtins(config.load_scenario("paper-obstacle"))
_EXPLICIT = msgspec.to_builtins(config.parse_scenario('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 1.0\ny = 2.0\n[[init.robot]]\nx = 4.0\ny = 2.0\n'))


def _paths(tree: object, prefix: tuple = ()) -> list[tuple]:
    if isinstance(tree, dict):
        return [p for k, v in tree.items() for p in [(*prefix, k), *_paths(v, (*prefix, k))]]
    if isinstance(tree, list):
        return [p for i, v in enumerate(tree) for p in [(*prefix, i), *_paths(v, (*prefix, i))]]
    return []


_SCALARS = st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=6) | _absurd


@st.composite
def scenario_texts(draw):
    base = json.loads(json.dumps(draw(st.sampled_from([_BASE, _EXPLICIT]))))
    path = draw(st.sampled_from(_paths(base)))
    parent = base
    for p in path[:-1]:
        parent = parent[p]
    how = draw(st.sampled_from(["replace", "replace", "replace", "drop", "unknown"]))
    if how == "replace":
        parent[path[-1]] = draw(_SCALARS | st.lists(_SCALARS, max_size=3))
    elif how == "drop" and isinstance(parent, dict):
        parent.pop(path[-1])
    elif isinstance(parent, dict):
        parent[f"zz{path[-1]}"] = draw(_SCALARS)
    try:
        return config._toml_dump(base)
    except TypeError:  # a value TOML cannot hold (None in a list): the file could not exist
        return config.to_toml(config.load_scenario("paper-free"))


def _load_property(text: str) -> None:
    try:
        scn = config.parse_scenario(text, "fuzz.toml")
    except ScenarioError:
        return
    again = config.parse_scenario(config.to_toml(scn), "again")  # what loads is what is recorded
    assert again == scn, f"round trip changed the scenario of:\n{text}"
    assert abs(scn.params.R0) <= config.BIG and scn.arena.half_size <= 1e7, text


@FAST
@given(scenario_texts())
def test_the_scenario_loader_refuses_only_with_a_scenario_error(text):
    _load_property(text)


@FAST
@given(st.text(max_size=200))
def test_arbitrary_text_is_a_scenario_error_or_a_scenario(text):
    _load_property(text)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@SLOW
@given(scenario_texts())
def test_the_scenario_loader_fuzzed_slow(text):
    _load_property(text)


@pytest.mark.slow
@pytest.mark.timeout(1800)
@SLOW
@given(st.text(max_size=300))
def test_arbitrary_text_fuzzed_slow(text):
    _load_property(text)
