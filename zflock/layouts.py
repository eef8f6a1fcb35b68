"""The flock's state arrays, and how a scenario starts them: the paper's circles, a seeded random
connected layout, or explicit. Core, not world: a robot given a scenario file finds its own start here."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from zflock.config import CirclesLayout, ExplicitLayout, RandomLayout, Scenario
from zflock.errors import ScenarioError


class State(NamedTuple):
    """True state of N robots; every field (N,). Headings are continuous (never wrapped)."""

    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray

    @property
    def q(self) -> np.ndarray:
        """Positions (N, 2)."""
        return np.stack([self.x, self.y], axis=1)

    def copy(self) -> State:
        return State(*(a.copy() for a in self))


def initial_state(scn: Scenario) -> State:
    """The state at t = 0. Random draws come from ``numpy.random.default_rng(scn.seed)``."""
    rng = np.random.default_rng(scn.seed)
    init = scn.init
    if isinstance(init, ExplicitLayout):
        cols = np.array([[r.x, r.y, r.theta, r.v, r.w] for r in init.robot], dtype=float).T
        return State(*cols)
    if isinstance(init, CirclesLayout):
        x, y = circles_positions(init.robots)
    elif isinstance(init, RandomLayout):
        x, y = random_positions(init.robots, init.spacing, init.link, rng)
    else:  # pragma: no cover - the Layout union is closed
        raise ScenarioError(f"unknown layout {init!r}")
    n = x.shape[0]
    theta = rng.uniform(init.theta_range[0], init.theta_range[1], n)
    v = rng.uniform(init.speed_range[0], init.speed_range[1], n)
    return State(x, y, theta, v, np.zeros(n))


def circles_positions(n: int) -> tuple[np.ndarray, np.ndarray]:
    """x_i = G sin(pi (i-1)/G + pi), y_i = G cos(pi (i-1)/G + pi), G = 4 for i < 6 else 8 (i 1-based).

    The paper's z = 1. These are two circles although the text says three (READINGS). Beyond 15
    robots the outer circle keeps filling with the same spacing and then wraps (the formula's own
    behaviour); use the random layout for large flocks.
    """
    i = np.arange(1, n + 1, dtype=float)
    gamma = np.where(i < 6, 4.0, 8.0)
    ang = math.pi * (i - 1) / gamma + math.pi
    return gamma * np.sin(ang), gamma * np.cos(ang)


def random_positions(n: int, spacing: float, link: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Grow a connected cloud: each robot lands within ``link`` of a randomly chosen earlier robot
    and at least ``spacing`` from all (a hash grid of cell ``spacing`` keeps the check local)."""
    pts = np.zeros((n, 2))
    grid: dict[tuple[int, int], list[int]] = {(0, 0): [0]}
    placed = 1
    tries = 0
    max_tries = 200 * n + 1000
    while placed < n:
        tries += 1
        if tries > max_tries:
            raise ScenarioError(f"random layout: could not place {n} robots with spacing {spacing} and link {link}")
        anchor = pts[rng.integers(placed)]
        r = rng.uniform(spacing, link)
        ang = rng.uniform(0.0, 2.0 * math.pi)
        cand = anchor + r * np.array([math.cos(ang), math.sin(ang)])
        cx, cy = int(math.floor(cand[0] / spacing)), int(math.floor(cand[1] / spacing))
        ok = True
        for gx in range(cx - 1, cx + 2):
            for gy in range(cy - 1, cy + 2):
                for j in grid.get((gx, gy), ()):
                    if (pts[j, 0] - cand[0]) ** 2 + (pts[j, 1] - cand[1]) ** 2 < spacing**2:
                        ok = False
                        break
                if not ok:
                    break
            if not ok:
                break
        if ok:
            pts[placed] = cand
            grid.setdefault((cx, cy), []).append(placed)
            placed += 1
    return pts[:, 0].copy(), pts[:, 1].copy()


def initial_neighbours_of(scn: Scenario, state0: State, i: int) -> set[int]:
    """Robot ``i``'s neighbours in G(0) by the paper's rule 1 (eps1 < r < R - eps2), r = hypot(q_i - q_j).

    Core, so that a robot knows whose tick-0 states its first command waits for; O(N) for one robot.
    """
    p = scn.params
    r = np.hypot(state0.x[i] - state0.x, state0.y[i] - state0.y)
    near = (r > p.eps1) & (r < p.R - p.eps2)
    near[i] = False
    return set(np.flatnonzero(near).tolist())
