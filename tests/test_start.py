"""The start, as the paper has it.

- A start with a pair closer than r0 is outside the theorem: ``check_precondition`` fails it and
  names the pair and the distance; ``zflock sim`` and ``zflock run`` refuse it (exit 2, nothing
  started, no run folder) unless ``--force`` (one flag in ``zflock run`` for this and memory).
- Tick 0 uses G(0): the t = 0 states are exchanged before the first command, in ``zflock sim``
  and in lockstep runs (which equal it: ``tests/test_runtime.py``).
"""

from __future__ import annotations

import json

import msgspec
import numpy as np
from helpers import write_scenario, zflock

from zflock.config import ExplicitLayout, RobotStart, load_scenario
from zflock.layouts import initial_neighbours_of, initial_state
from zflock.world import sim
from zflock.world.goals import check_precondition, start_refusal
from zflock.world.tick import initial_graph

REASON = "robots 0 and 1 start 0 m apart, closer than r0 = 1 (and 2 more pairs)"


def _close_start():
    """Two robots at the same point and one 0.3 m away (the issue's example)."""
    starts = [RobotStart(x=0.0, y=0.0), RobotStart(x=0.0, y=0.0), RobotStart(x=0.3, y=0.0)]
    return msgspec.structs.replace(load_scenario("paper-free"), init=ExplicitLayout(robot=starts), name="close")


def test_precondition_fails_a_pair_closer_than_r0_and_names_it():
    """Mutants killed: r0 not checked (the old precondition_ok true), pairs unsorted, the distance
    or the pair left out of the reason, r <= r0 vs < r0 at a pair exactly r0 apart."""
    scn = _close_start()
    pre = check_precondition(scn, initial_state(scn))
    assert not pre.ok and pre.too_close == [(0, 1, 0.0), (0, 2, 0.3), (1, 2, 0.3)], pre
    assert pre.warnings[0].startswith(REASON), pre.warnings
    assert start_refusal(pre).endswith("refused (--force runs it anyway)")
    paper = load_scenario("paper-free")
    ok = check_precondition(paper, initial_state(paper))
    assert ok.ok and ok.too_close == [] and start_refusal(ok) == "", ok
    at_r0 = msgspec.structs.replace(scn, init=ExplicitLayout(robot=[RobotStart(x=0.0, y=0.0), RobotStart(x=1.0, y=0.0)]))
    assert check_precondition(at_r0, initial_state(at_r0)).too_close == [], "exactly r0 apart is not closer than r0"


def test_sim_and_run_refuse_a_start_closer_than_r0_unless_forced(tmp_path):
    path = write_scenario(tmp_path / "close.toml", _close_start(), duration=0.1)
    for cmd in ("sim", "run"):
        out = tmp_path / f"refused-{cmd}"
        r = zflock(cmd, str(path), "--out", str(out))
        assert r.returncode == 2 and REASON in r.stderr and "--force" in r.stderr, f"zflock {cmd}: rc {r.returncode}, {r.stderr[-1000:]}"
        assert not out.exists(), f"zflock {cmd} refused, yet made {list(out.rglob('*'))}"
        forced = zflock(cmd, str(path), "--out", str(tmp_path / f"forced-{cmd}"), "--force", "--json")
        assert forced.returncode == 0, f"zflock {cmd} --force: rc {forced.returncode}, {forced.stderr[-2000:]}"
        doc = json.loads(forced.stdout)
        assert doc["precondition_ok"] is False and doc["robots"] == 3 and doc["collisions"] > 0, doc
        assert REASON in forced.stderr, "forced, it still says why the start is outside the theorem"
    help_text = " ".join(zflock("run", "--help").stdout.split())  # argparse wraps the help
    assert "closer than r0" in help_text and "memory" in help_text, "one --force, and its help says it covers both"


def test_tick_zero_commands_use_the_t0_states_of_g0():
    """``zflock sim``'s tick 0: every robot's command graph is exactly its G(0) neighbours (the one
    helper robots use, ``layouts.initial_neighbours_of``, agrees with the world's ``initial_graph``),
    and u is not zero. Mutant killed: the old start (tick 0 with no neighbours, u = 0)."""
    scn = load_scenario("paper-free")
    st0 = initial_state(scn)
    flock = sim._Flock(scn)
    _sensed, cmd, src, dst, _ = flock.decide(st0, None, 0, sim.tick.nothing_applied(scn.robots))
    i, j, _r = initial_graph(scn, st0)
    g0 = [set() for _ in range(scn.robots)]
    for a, b in zip(i.tolist(), j.tolist()):
        g0[a].add(b)
        g0[b].add(a)
    got = [set(dst[src == k].tolist()) for k in range(scn.robots)]
    assert got == g0 == [initial_neighbours_of(scn, st0, k) for k in range(scn.robots)], got
    assert np.count_nonzero(cmd.u) == scn.robots, f"tick 0's u uses the neighbours: {cmd.u}"
