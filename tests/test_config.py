"""Scenario files: refused with a message naming the key, round trips, layouts and CLI overrides."""

from __future__ import annotations

import math

import numpy as np
import pytest

from zflock import config
from zflock.config import ExplicitLayout, load_scenario, parse_scenario, to_toml, with_overrides
from zflock.errors import ScenarioError
from zflock.layouts import circles_positions, initial_state


@pytest.mark.parametrize(
    "text, names",
    [
        ("foo = 1", ["foo"]),
        ("[params]\nfoo = 1", ["foo", "$.params"]),
        ("[timing]\nspeed = 2.0", ["speed", "$.timing"]),
        ("[params]\nR0 = -1.0", ["$.params.R0", "> 0"]),
        ("[params]\nU_M = 0.0", ["$.params.U_M"]),
        ("[params]\nr0 = nan", ["$.params.r0"]),
        # theta_r is bounded now (|theta_r| <= 1e6): NaN and inf fail the bound, still naming the key
        ("[params]\ntheta_r = nan", ["$.params.theta_r"]),
        ("[params]\ntheta_r = inf", ["$.params.theta_r"]),
        ("[params]\na = 7.0", ["params.a"]),
        ("[params]\neps1 = 3.5", ["params.eps1"]),
        ("[params]\neps2 = 9.0", ["params.eps2"]),
        ("[params]\nL1 = 2.0\nM1 = 1.0", ["params.L1"]),
        ("[timing]\ndt = 2.0", ["$.timing.dt"]),
        ("[timing]\nduration = nan", ["$.timing.duration"]),
        ("[[obstacles]]\nx = 1.0\ny = 1.0\nradius = 0.0", ["$.obstacles[0].radius"]),
        ("[leader]\nid = 20", ["leader.id", "20"]),
        ('[init]\nlayout = "hexagon"', ["$.init.layout", "hexagon"]),
        ('[init]\nlayout = "circles"\nrobots = 0', ["$.init.robots"]),
        ('[init]\nlayout = "random"\nlink = 2.0\nspacing = 3.0', ["link", "spacing", "$.init"]),
        ('[init]\nlayout = "circles"\ntheta_range = [1.0, 0.0]', ["theta_range", "$.init"]),
        ('[init]\nlayout = "explicit"\n[[init.robot]]\ny = 1.0', ["`x`", "$.init.robot[0]"]),
        ('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 0.0\ny = nan', ["$.init.robot[0].y"]),
        ("[params\n", ["not valid TOML"]),
        ("[faults]\nloss = 1.5", ["$.faults.loss", "<= 1"]),
        ("[faults]\nduplicate = -0.1", ["$.faults.duplicate", ">= 0"]),
        ("[faults]\nburst_p_bad_good = 0.0", ["$.faults.burst_p_bad_good", "> 0"]),
        ("[faults]\ndelay_ticks = -1", ["$.faults.delay_ticks"]),
        ("[faults]\ndelay_ticks = 100000", ["$.faults.delay_ticks", "<= 10000"]),
        ("[faults]\ndelay = 3", ["delay", "$.faults"]),
        ("[faults]\njitter_ms = nan", ["$.faults.jitter_ms"]),
        ("[faults]\ndelay_ms = 50.0", ["faults.delay_ms", "faults.delay_ticks"]),  # lockstep counts ticks
        ('[runtime]\nmode = "realtime"\n[faults]\njitter_ticks = 2', ["faults.jitter_ticks", "faults.jitter_ms"]),
        ("[faults]\nsenders = [15]", ["faults.senders", "[15]"]),
        ('[controller]\nkind = "fancy"', ["$.controller.kind", "fancy"]),
        ("[controller]\nttl = 0.0", ["$.controller.ttl", "> 0"]),
        ("[controller]\nttl = nan", ["$.controller.ttl"]),
        ("[controller]\nwindow = 3", ["window", "$.controller"]),
        # a robust TTL not above the oldest a state can arrive: (1 + 99) ticks of 0.01 s = 1.0 s
        ('[controller]\nkind = "robust"\n[faults]\ndelay_ticks = 99', ["controller.ttl 1.0", "1.000 s old"]),
        ('[controller]\nkind = "robust"\nttl = 0.1\n[faults]\ndelay_ticks = 5\njitter_ticks = 2\nreorder = 0.1', ["controller.ttl 0.1", "0.100 s old"]),
        ('[runtime]\nmode = "realtime"\n[controller]\nkind = "robust"\nttl = 0.5\n[faults]\ndelay_ms = 490.0', ["controller.ttl 0.5", "0.510 s old"]),
    ],
)
def test_bad_scenarios_are_refused_naming_the_key(text, names):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text, "bad.toml")
    msg = str(err.value)
    assert msg.startswith("bad.toml"), f"{text!r}: message does not say which file: {msg}"
    for name in names:
        assert name in msg, f"{text!r}: {name!r} not in the message {msg!r}"


@pytest.mark.parametrize("name", config.builtin_names())
def test_builtins_round_trip_through_toml(name):
    scn = load_scenario(name)
    again = parse_scenario(to_toml(scn), "round trip")
    assert again == scn, f"{name}: to_toml -> parse changed the scenario"


def test_custom_scenario_round_trips_every_field():
    text = """
name = "custom \\"quoted\\""
seed = 42
[params]
theta_r_rate = 0.05
sensing_range = 2.5
[limits]
u_max = 2.0
tau_max = inf
[leader]
id = 1
v_r = 0.4
[[obstacles]]
x = 1.5
y = -2.0
radius = 0.75
[[obstacles]]
x = 10.0
y = 3.0
radius = 2.0
[init]
layout = "explicit"
[[init.robot]]
x = 0.0
y = 0.0
theta = 0.1
[[init.robot]]
x = 4.0
y = 0.5
v = 0.3
w = -0.1
"""
    scn = parse_scenario(text)
    assert parse_scenario(to_toml(scn)) == scn
    assert math.isinf(scn.limits.tau_max) and scn.limits.u_max == 2.0
    assert [o.radius for o in scn.obstacles] == [0.75, 2.0]


def test_explicit_layout_is_the_initial_state():
    scn = parse_scenario(
        '[init]\nlayout = "explicit"\n[[init.robot]]\nx = 1.0\ny = 2.0\ntheta = 0.5\nv = 0.25\nw = -0.5\n'
        "[[init.robot]]\nx = -3.0\ny = 4.0\n"
    )
    assert isinstance(scn.init, ExplicitLayout) and scn.robots == 2
    st = initial_state(scn)
    assert np.array_equal(np.stack(st, 1), [[1.0, 2.0, 0.5, 0.25, -0.5], [-3.0, 4.0, 0.0, 0.0, 0.0]])


def test_circles_layout_is_the_papers():
    scn = load_scenario("paper-free")
    st = initial_state(scn)
    x, y = circles_positions(15)
    assert np.array_equal(st.x, x) and np.array_equal(st.y, y)
    i = np.arange(1, 16)
    gamma = np.where(i < 6, 4.0, 8.0)
    assert np.allclose(np.hypot(x, y), gamma), "robots 1-5 on radius 4, the rest on radius 8"
    lo, hi = scn.init.theta_range
    assert np.all((st.theta >= lo) & (st.theta <= hi)) and np.all((st.v >= 0) & (st.v <= 1)) and np.all(st.w == 0)


def test_seed_and_robots_overrides():
    base = load_scenario("random")
    a = initial_state(with_overrides(base, seed=1))
    b = initial_state(with_overrides(base, seed=2))
    assert not np.array_equal(a.x, b.x), "different seeds must give different random starts"
    assert np.array_equal(a.x, initial_state(with_overrides(base, seed=1)).x), "the same seed, the same start"
    bigger = load_scenario("random", robots=45, seed=3)
    assert bigger.robots == 45 and bigger.seed == 3 and initial_state(bigger).x.size == 45
    assert load_scenario("paper-free", robots=7).robots == 7


@pytest.mark.parametrize(
    "kwargs, needle",
    [({"seed": -1}, "--seed"), ({"robots": 0}, "--robots"), ({"robots": 2_000_000}, "--robots")],
)
def test_bad_overrides_are_refused(kwargs, needle):
    with pytest.raises(ScenarioError, match=needle):
        load_scenario("random", **kwargs)


def test_robots_override_refused_for_explicit_layout():
    scn = parse_scenario('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 0.0\ny = 0.0\n')
    with pytest.raises(ScenarioError, match="explicit"):
        with_overrides(scn, robots=3)


def test_leader_must_remain_a_robot_after_robots_override():
    with pytest.raises(ScenarioError, match="leader.id"):
        with_overrides(parse_scenario("[leader]\nid = 5"), robots=3)


def test_unknown_scenario_name_lists_the_builtins(tmp_path):
    with pytest.raises(ScenarioError) as err:
        load_scenario(str(tmp_path / "missing.toml"))
    for name in config.builtin_names():
        assert name in str(err.value)


def test_scenario_from_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(to_toml(load_scenario("paper-obstacle")))
    assert load_scenario(path) == load_scenario("paper-obstacle")
    path.write_bytes(b"\xff\xfe not text")
    with pytest.raises(ScenarioError, match=str(path)):
        load_scenario(path)


def test_no_faults_by_default_and_faults_round_trip():
    """The paper's scenarios have a perfect radio and their TOML no [faults] table; a scenario with
    one round-trips. Kills: a default Faults() written into every recording, a field lost on the way."""
    for name in config.builtin_names():
        scn = load_scenario(name)
        assert scn.faults is None and "[faults]" not in to_toml(scn), name
    text = "[faults]\nloss = 0.1\nburst_p_good_bad = 0.02\ndelay_ticks = 3\njitter_ticks = 1\nreorder = 0.05\nduplicate = 0.01\nsenders = [0, 2]\n"
    scn = parse_scenario(text)
    assert parse_scenario(to_toml(scn)) == scn and scn.faults.delay_ticks == 3 and scn.faults.senders == [0, 2]


def test_fault_settings_from_the_command_line():
    """``--fault KEY=VALUE`` sets [faults] keys, validated like a file. Kills: values taken as
    strings, a setting replacing the whole table, an unknown key accepted."""
    scn = config.with_faults(load_scenario("paper-free"), ["loss=0.3", "delay_ticks = 2", "receivers=[1, 3]"])
    assert (scn.faults.loss, scn.faults.delay_ticks, scn.faults.receivers) == (0.3, 2, [1, 3])
    again = config.with_faults(scn, ["duplicate=0.1"])
    assert (again.faults.loss, again.faults.duplicate) == (0.3, 0.1), "a second setting kept the first"
    assert config.with_faults(scn, []) is scn
    for bad, needle in (["loss"], "KEY=VALUE"), (["loss=abc"], "TOML value"), (["lose=0.1"], "lose"), (["loss=2"], "$.faults.loss"):
        with pytest.raises(ScenarioError, match=needle.replace("$", r"\$")):
            config.with_faults(scn, bad)


def test_controller_is_plain_by_default_and_left_out_of_the_toml():
    """The paper's scenarios run the plain law and their TOML (a recording's metadata) has no
    [controller] table; a robust one round-trips with its TTL. Kills: a default table written into
    every recording, kind or ttl lost on the way, a robust scenario written as plain."""
    for name in config.builtin_names():
        scn = load_scenario(name)
        assert scn.controller == config.Controller() and "[controller]" not in to_toml(scn), f"{name}: {scn.controller}"
    scn = parse_scenario('[controller]\nkind = "robust"\nttl = 0.25\n')
    again = parse_scenario(to_toml(scn))
    assert again == scn and (again.controller.kind, again.controller.ttl) == ("robust", 0.25), to_toml(scn)


def test_robust_ttl_check_is_against_the_faults_and_only_for_robust():
    """Just above the oldest arrival is accepted; the plain law has no TTL, so any delay passes.
    Kills: `>` for `>=` (1.0 s accepted above), the check applied to plain, the reorder hold or
    jitter left out of the age, realtime's wall ms not scaled by time_scale."""
    ok = {
        "lockstep, 99 ticks old": '[controller]\nkind = "robust"\n[faults]\ndelay_ticks = 98',
        "plain, 10 s late": "[faults]\ndelay_ticks = 999",
        "realtime 0.49 s": '[runtime]\nmode = "realtime"\n[controller]\nkind = "robust"\nttl = 0.5\n[faults]\ndelay_ms = 470.0',
    }
    for what, text in ok.items():
        assert parse_scenario(text, what).faults is not None, what
    scaled = '[runtime]\nmode = "realtime"\ntime_scale = 2.0\n[controller]\nkind = "robust"\nttl = 0.5\n[faults]\ndelay_ms = 240.0'
    with pytest.raises(ScenarioError, match="0.500 s old"):  # 240 wall ms at 2x = 0.48 simulated s, + 0.02
        parse_scenario(scaled, "scaled")
    for extra in ("jitter_ticks = 1", "reorder = 0.5"):  # 98 ticks + 1 jitter / + a 2-tick hold
        with pytest.raises(ScenarioError, match="controller.ttl"):
            parse_scenario(f'[controller]\nkind = "robust"\n[faults]\ndelay_ticks = 98\n{extra}', extra)


def test_controller_override():
    """``with_overrides(controller=...)``: kind set, ttl kept, checked like a file. Kills: the
    override ignored, the table replaced (ttl lost), an unknown kind accepted."""
    scn = parse_scenario("[controller]\nttl = 0.3\n")
    robust = with_overrides(scn, controller="robust")
    assert (robust.controller.kind, robust.controller.ttl) == ("robust", 0.3), robust.controller
    assert with_overrides(robust, controller="plain").controller.kind == "plain"
    with pytest.raises(ScenarioError, match=r"\$.controller.kind"):
        with_overrides(scn, controller="fancy")
    late = parse_scenario("[controller]\nttl = 0.3\n[faults]\ndelay_ticks = 50\n")  # plain: fine; robust: 0.51 s old > ttl
    with pytest.raises(ScenarioError, match="controller.ttl 0.3"):
        with_overrides(late, controller="robust")
