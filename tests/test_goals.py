"""The goal tracker's flock-wide figures come from the run, not from whichever robots the last tick held."""

from __future__ import annotations

import numpy as np

from zflock.config import load_scenario
from zflock.layouts import State, initial_state
from zflock.world.goals import GoalTracker, check_precondition


def test_a_last_tick_with_few_robots_does_not_shrink_the_flock() -> None:
    """A recorder killed mid-tick leaves a last tick with only a few robots' odometry; the tracker
    must still report the scenario's 15 robots and the bound of 14 neighbours (it used to take
    both from the last tick: 3 robots, bound_u for 2)."""
    scn = load_scenario("paper-free")
    st = initial_state(scn)
    tracker = GoalTracker(scn, check_precondition(scn, st))
    none = np.zeros(0, np.int64)
    tracker.update(0, 0, st, np.zeros(15), np.zeros(15), none, none)
    few = State(*(a[:3] for a in st))
    tracker.update(1, 10_000_000, few, np.zeros(3), np.zeros(3), none, none)
    g = tracker.result()
    p = scn.params
    from zflock.agent.control import phi_max  # the bound by the paper's formula: (N - 1)(max|phi| + M1)

    assert g.robots == 15, f"robots {g.robots} after a last tick of 3"
    assert np.isclose(g.bound_u, 14 * (phi_max(p) + p.M1)), f"bound_u {g.bound_u}, expected 14 (max|phi| + M1)"
