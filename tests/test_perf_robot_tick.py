"""The robot's per-tick work made cheaper (issue 11) decides exactly as before: robots replayed in
process on a ``zflock sim`` recording (``tools/bench/robot_tick.py``) command bit for bit what the
sim commanded, plain and robust, with obstacles and a leader; the brain's shortcut past states
farther than R keeps the edge rule's decisions at R itself."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from zflock import keys, protocol
from zflock.agent import control
from zflock.agent.brain import Brain
from zflock.config import load_scenario, with_overrides
from zflock.nodes.runner import Drops
from zflock.tools.bench import robot_tick


@pytest.mark.parametrize(
    ("name", "controller", "ticks"),
    [("paper-free", None, 80), ("paper-free", "robust", 80), ("paper-obstacle", None, 120)],
)
def test_replayed_robots_command_exactly_what_the_sim_commanded(name, controller, ticks):
    scn = load_scenario(name)
    if controller:
        scn = with_overrides(scn, controller=controller)
    inp = robot_tick.record(scn, ticks)
    if name == "paper-obstacle":
        assert any(inp.beta[k] for k in range(ticks)), "the replay reaches the obstacle"
    _clock, bad, drops = robot_tick.replay(scn, inp, ticks)
    assert not bad, f"{len(bad)} decisions differ from zflock sim's commands; first: {bad[0]}"
    assert drops == 0, "a replayed run is a healthy one: nothing refused"


def _state(rid: int, x: float, y: float = 0.0) -> protocol.RobotState:
    return protocol.RobotState(run="t", tick=0, t_ns=0, id=rid, x=x, y=y, theta=0.3, v=0.5, w=0.0)


def test_states_at_and_beyond_r_decide_as_the_edge_rule_does():
    scn = load_scenario("paper-free")
    R = scn.params.R
    odom = protocol.Odometry(run="t", tick=0, t_ns=0, id=0, x=0.0, y=0.0, theta=0.0, v=0.2, w=0.0)
    # distances just inside R, at R and just beyond: with a graph that had them all, only those < R stay
    xs = [np.nextafter(R, 0.0), R, np.nextafter(R, 2 * R), R * (1 + 1e-7), R * (1 + 1e-5), R - 1.0, 3.0]
    states = [_state(j + 1, float(x)) for j, x in enumerate(xs)]
    brain = Brain(0, scn)
    brain.started = True
    brain.edges = {s.id for s in states}
    d = brain.decide(odom, states, [])
    r = np.hypot(np.array(xs), 0.0)
    want = control.hysteresis_edges(np.ones(len(xs), bool), r, np.zeros(len(xs), bool), scn.params)
    assert d.neighbours == [s.id for s, k in zip(states, want) if k] == [1, 6, 7], d.neighbours
    # and a graph not started yet: rule 1 on the same states (eps1 < r < R - eps2), then started
    fresh = Brain(0, scn)
    d0 = fresh.decide(odom, states, [])
    assert d0.neighbours == [7] and fresh.started


def test_intake_caches_keys_but_refuses_what_it_refused_before():
    it = protocol.Intake("t", robots=3)
    key = keys.state("t", (0, 0), 1)
    good = protocol.encode(_state(1, 1.0))
    assert it.take(key, good).id == 1 and it.take(key, good).id == 1  # the second from the key cache
    with pytest.raises(Exception) as exc:
        it.take(keys.state("t", (0, 0), 2), good)
    assert exc.value.reason == "id_mismatch"
    for _ in range(2):  # a key of another run is refused every time, never cached
        with pytest.raises(Exception) as exc:
            it.take(keys.state("u", (0, 0), 1), good)
        assert exc.value.reason == "wrong_run"
    odom = protocol.encode(protocol.Odometry(run="t", tick=0, t_ns=0, id=1, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))
    for payload, reason in ((b"not json", "malformed"), (b'{"type":"state"', "malformed"), (odom, "wrong_type"), (good[:-1] + b',"x":1e999}', None)):
        with pytest.raises(Exception) as exc:
            it.take(key, payload)
        try:  # the reason decode gives, as before the key cache and the fast path
            protocol.decode(protocol.decoder(protocol.RobotState), payload, run="t", robots=3)
        except Exception as e:  # noqa: BLE001
            want = e.reason
        assert exc.value.reason == (reason or want) and (reason in (None, want) or reason == "wrong_type"), (payload, exc.value.reason, want)
    for i in range(protocol.KEY_CACHE + 10):  # a flood of distinct keys keeps the cache bounded
        try:
            it.take(keys.state("t", (i, 0), 1), good)
        except Exception:  # noqa: BLE001 - only the cache's size matters here
            pass
    assert len(it._keys) <= protocol.KEY_CACHE


def test_bench_robot_tick_prints_its_table_in_a_tiny_mode(capsys):
    """python -m zflock.tools.bench.robot_tick with a few ticks: one row per phase and the verdict."""
    assert robot_tick.main(["--ticks", "4", "--cold-ticks", "2", "--count-ticks", "2", "--repeat", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("zflock robot tick benchmark: paper-free")
    labels = [label for _name, label in robot_tick.PHASES]
    assert [line[2:40].rstrip() for line in out[4 : 4 + len(labels)]] == labels, out
    assert out[-1].strip().startswith("every decision equals zflock sim's command")


def test_screen_and_inbox_still_count_what_they_refuse():
    scn = load_scenario("paper-free")
    drops = Drops(logging.getLogger("test_perf"))
    from zflock.agent.inbox import LockstepInbox, Screen

    box = LockstepInbox(drops, Screen(scn, drops))
    box.tick = 1
    assert box.add(_state(1, 1.0), True)
    far = protocol.RobotState(run="t", tick=0, t_ns=0, id=2, x=1e9, y=0.0, theta=0.0, v=0.0, w=0.0)
    assert not box.add(far, True) and drops.counters.get("state_implausible") == 1
    assert box.heard(0, {1}) and not box.heard(0, {1, 2}) and box.missing(0, {1, 2}) == [2]
    assert [s.id for s in box.take(1)] == [1]
