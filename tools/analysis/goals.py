"""The goals of a recorded run, recomputed the way the run computed them.

``zflock sim --json`` and ``zflock analyze`` give the same numbers for the same run: the scenario
is rebuilt from the recorded TOML, the theorem's precondition is checked on the tick-0 odometry,
and ``world.goals.GoalTracker`` is fed once per odometry tick k with the true states of tick k,
per robot the latest computed command with tick <= k (in lockstep exactly tick k's; realtime
commands are asynchronous), the latest graph with tick <= k, the projection agents of tick k and
the clip flags of the tick-k odometry. A robot without odometry at a tick (dead, or missed by the
recorder) is left out of that tick. The vectorised minimum distance and "no edge removed" hints
spare the tracker its per-tick searches.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from zflock.config import Scenario
from zflock.layouts import State
from zflock.tools.analysis.replay import BLOCK_VALUES, Replay, state_at
from zflock.world.goals import Goals, GoalTracker, Precondition, check_precondition

ALL_PAIRS_MAX_ROBOTS = 200  # up to this many robots the per-tick minimum distance is one vectorised pass


def min_distances(rp: Replay) -> np.ndarray | None:
    """(T,) exact minimum pairwise distance of the robots present per tick (inf below two), or None above ALL_PAIRS_MAX_ROBOTS.

    The values are those ``neighbours.min_distance`` gives: the same hypot of the same differences.
    """
    n = rp.n
    if n > ALL_PAIRS_MAX_ROBOTS:
        return None
    i, j = np.triu_indices(n, 1)
    out = np.full(rp.ticks.size, math.inf)
    if i.size == 0:
        return out
    step = max(1, BLOCK_VALUES // i.size)
    for a in range(0, rp.ticks.size, step):
        x, y = rp.x[a : a + step], rp.y[a : a + step]
        r = np.hypot(x[:, i] - x[:, j], y[:, i] - y[:, j])
        out[a : a + step] = np.where(np.isnan(r), math.inf, r).min(axis=1)  # NaN: a robot absent
    return out


def unchanged_edges(rp: Replay) -> np.ndarray:
    """(T,) True where tick k has the same robots and the very same directed edges as tick k - 1 (so none was removed)."""
    lens = np.diff(rp.g_ptr)
    g_count = lens.size
    same_msg = np.zeros(g_count, dtype=bool)  # message m lists the same edges, in the same order, as m - 1
    if g_count > 1:
        eq_len = np.concatenate([[False], lens[1:] == lens[:-1]])
        owner = np.repeat(np.arange(g_count), lens)
        e = np.arange(owner.size)
        cand = eq_len[owner]
        prev = np.where(cand, e - lens[owner], e)  # the same position in the message before
        differs = cand & ((rp.g_src != rp.g_src[prev]) | (rp.g_dst != rp.g_dst[prev]))
        same_msg = eq_len & (np.bincount(owner[differs], minlength=g_count) == 0)
    g = rp.graph_of_tick
    out = np.zeros(rp.ticks.size, dtype=bool)
    same_graph = (g[1:] == g[:-1]) | ((g[1:] == g[:-1] + 1) & (g[:-1] >= 0) & same_msg[np.maximum(g[1:], 0)])
    out[1:] = same_graph & (rp.present[1:] == rp.present[:-1]).all(axis=1)
    return out


def tick_scenario(rp: Replay) -> Scenario:
    """The scenario with dt = the recorded tick: a realtime world integrates at 1 / world_hz (world/node.py)."""
    scn = rp.scn
    if rp.rec.info.mode != "realtime":
        return scn
    return msgspec.structs.replace(scn, timing=msgspec.structs.replace(scn.timing, dt=1.0 / scn.runtime.world_hz))


def goals(rp: Replay, d_min: np.ndarray | None = None) -> tuple[Goals, Precondition]:
    """Feed GoalTracker tick by tick as the run did (module docstring); the goals and the precondition."""
    everyone = np.arange(rp.n)
    scn = tick_scenario(rp)
    pre = check_precondition(scn, state_at(rp, 0, everyone[rp.present[0]]))
    tracker = GoalTracker(scn, pre)
    if d_min is None:
        d_min = min_distances(rp)
    unchanged = unchanged_edges(rp).tolist()
    d_list = [None] * rp.ticks.size if d_min is None else d_min.tolist()
    beta = rp.beta_max.tolist()
    ticks, t_ns, clip_u, clip_tau = rp.ticks.tolist(), rp.t_ns.tolist(), rp.clipped_u.tolist(), rp.clipped_tau.tolist()
    full = rp.present.all(axis=1).tolist()
    compact = np.full(rp.n, -1, dtype=np.int64)
    for k in range(rp.ticks.size):
        src, dst = rp.edges(k)
        if full[k]:
            state = State(rp.x[k], rp.y[k], rp.theta[k], rp.v[k], rp.w[k])
            u, tau = rp.u[k], rp.tau[k]
        else:  # leave absent robots out; the tracker numbers the robots it is given 0..n-1
            ids = everyone[rp.present[k]]
            state = state_at(rp, k, ids)
            u, tau = rp.u[k, ids], rp.tau[k, ids]
            compact[:] = -1
            compact[ids] = np.arange(ids.size)
            keep = (compact[src] >= 0) & (compact[dst] >= 0)
            src, dst = compact[src[keep]], compact[dst[keep]]
        tracker.update(
            ticks[k],
            t_ns[k],
            state,
            u,
            tau,
            src,
            dst,
            beta_theta_ddot=rp.beta_max[k : k + 1] if beta[k] > -math.inf else None,
            clipped_u=clip_u[k],
            clipped_tau=clip_tau[k],
            edges_removed=False if unchanged[k] else None,
            d_min=d_list[k],
        )
    return tracker.result(), pre
