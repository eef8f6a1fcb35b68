"""The goals of a recorded run, recomputed the way the run computed them.

``zflock sim --json`` and ``zflock analyze`` give the same numbers for the same run: the scenario
is rebuilt from the recorded TOML, the theorem's precondition is checked on the tick-0 odometry,
and ``world.goals.GoalTracker`` is fed once per odometry tick k with the true states of tick k,
per robot the latest computed command with tick <= k (in lockstep exactly tick k's; realtime
commands are asynchronous), the latest graph with tick <= k, the projection agents of tick k and
the clip flags of the tick-k odometry. A robot without odometry at a tick (dead, or missed by the
recorder) is left out of that tick, and so is a robot the world braked at it (not in the flock
there; its body still counts in the minimum distance). The vectorised minimum distance and "no
edge removed" hints spare the tracker its per-tick searches.

``braking``: who the world braked (``Graph.braked``: no fresh command at that tick) — per robot
its braked ticks, its longest braked stretch [s] and the run's total.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from zflock import keys, protocol
from zflock.config import Scenario
from zflock.layouts import State
from zflock.tools.analysis.replay import BLOCK_VALUES, Replay, state_at
from zflock.world.goals import Goals, GoalTracker, Precondition, check_precondition
from zflock.world.neighbours import min_distance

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


Braked = tuple[np.ndarray, np.ndarray, np.ndarray]  # braked_entries: graph ticks, braked ticks, braked ids


def unchanged_edges(rp: Replay, counted: np.ndarray | None = None) -> np.ndarray:
    """(T,) True where tick k has the same robots (``counted``, default present) and the very same directed edges as tick k - 1 (so none was removed)."""
    counted = rp.present if counted is None else counted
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
    out[1:] = same_graph & (counted[1:] == counted[:-1]).all(axis=1)
    return out


def braked_mask(rp: Replay, entries: Braked | None = None) -> np.ndarray:
    """(T, N) True where the graph in force at odometry tick k (the latest with tick <= k, as for the
    edges) lists the robot braked: the world's command of tick k for it was the brake."""
    g_ticks, b_tick, b_id = braked_entries(rp) if entries is None else entries
    t_count = rp.ticks.size
    if not b_tick.size:
        return np.zeros(rp.present.shape, dtype=bool)
    # Graph message p is in force over the odometry ticks [lo[p], lo[p + 1]): one range per entry,
    # filled with a difference array (no loop over ticks or entries).
    lo = np.searchsorted(rp.ticks, g_ticks, side="left")
    hi = np.append(lo[1:], t_count)
    p = np.searchsorted(g_ticks, b_tick)
    diff = np.zeros((t_count + 1, rp.n), dtype=np.int32)
    np.add.at(diff, (lo[p], b_id), 1)
    np.add.at(diff, (hi[p], b_id), -1)
    return np.cumsum(diff[:-1], axis=0) > 0


def tick_scenario(rp: Replay) -> Scenario:
    """The scenario with dt = the recorded tick: a realtime world integrates at 1 / world_hz (world/node.py)."""
    scn = rp.scn
    if rp.rec.info.mode != "realtime":
        return scn
    return msgspec.structs.replace(scn, timing=msgspec.structs.replace(scn.timing, dt=1.0 / scn.runtime.world_hz))


def goals(rp: Replay, d_min: np.ndarray | None = None, entries: Braked | None = None) -> tuple[Goals, Precondition]:  # long: one feed loop, kept whole
    """Feed GoalTracker tick by tick as the run did (module docstring); the goals and the precondition.

    A robot the world braked at a tick (no fresh command: dead, frozen, not yet commanding) is
    out of the flock there: left out of headings, speeds, commands and the graph, as an absent
    one is; its body still counts in the minimum distance (the others may run into it).
    """
    everyone = np.arange(rp.n)
    scn = tick_scenario(rp)
    pre = check_precondition(scn, state_at(rp, 0, everyone[rp.present[0]]))
    tracker = GoalTracker(scn, pre)
    if d_min is None:
        d_min = min_distances(rp)
    braked = braked_mask(rp, entries)
    counted = rp.present & ~braked
    unchanged = unchanged_edges(rp, counted).tolist()
    d_list = [None] * rp.ticks.size if d_min is None else d_min.tolist()
    beta = rp.beta_max.tolist()
    ticks, t_ns, clip_u, clip_tau = rp.ticks.tolist(), rp.t_ns.tolist(), rp.clipped_u.tolist(), rp.clipped_tau.tolist()
    full = counted.all(axis=1).tolist()
    any_braked = braked.any(axis=1).tolist()
    compact = np.full(rp.n, -1, dtype=np.int64)
    for k in range(rp.ticks.size):
        src, dst = rp.edges(k)
        if full[k]:
            state = State(rp.x[k], rp.y[k], rp.theta[k], rp.v[k], rp.w[k])
            u, tau = rp.u[k], rp.tau[k]
        else:  # leave absent and braked robots out; the tracker numbers the robots it is given 0..n-1
            ids = everyone[counted[k]]
            state = state_at(rp, k, ids)
            u, tau = rp.u[k, ids], rp.tau[k, ids]
            compact[:] = -1
            compact[ids] = np.arange(ids.size)
            keep = (compact[src] >= 0) & (compact[dst] >= 0)
            src, dst = compact[src[keep]], compact[dst[keep]]
            if d_list[k] is None and any_braked[k]:  # the braked bodies are still there
                d_list[k] = min_distance(state_at(rp, k, everyone[rp.present[k]]).q, scn.params.R)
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


_GraphBraked = msgspec.defstruct(
    "GraphBrakedView", [("run", str), ("tick", int), ("braked", list[int], msgspec.field(default_factory=list))],
    kw_only=True, tag_field="type", tag=protocol.Graph.__struct_config__.tag,
)


def braked_entries(rp: Replay) -> Braked:
    """(G,) the recorded graph ticks, ascending; (B,) tick and (B,) robot of each braked entry.

    From the Replay if it decodes ``Graph.braked`` (``graph_tick``, ``braked_tick``, ``braked_id``),
    else one pass of its own over the graph channel (recordings before the field: nobody braked).
    """
    if getattr(rp, "braked_tick", None) is not None:
        return np.unique(rp.graph_tick), rp.braked_tick, rp.braked_id
    run = rp.rec.info.run
    dec = msgspec.json.Decoder(_GraphBraked)
    g_ticks: list[int] = []
    b_tick: list[int] = []
    b_id: list[int] = []
    for batch in rp.rec.iter_chunks({keys.graph(run)}):
        for payload in batch.payloads.get(keys.graph(run), ()):
            try:
                m = dec.decode(payload)
            except (msgspec.ValidationError, msgspec.DecodeError):
                continue  # counted by the Replay's own decoding of the channel
            if m.run != run or any(not 0 <= i < rp.n for i in m.braked):
                continue
            g_ticks.append(m.tick)
            b_tick += [m.tick] * len(m.braked)
            b_id += m.braked
    return np.unique(np.array(g_ticks, np.int64)), np.array(b_tick, np.int64), np.array(b_id, np.int64)


def braking(rp: Replay, entries: Braked | None = None) -> dict:
    """Who the world braked: ``{"robots": {id: {ticks, longest_s, stretches, first_tick, last_tick}},
    "total_ticks", "total_s"}`` (robot-ticks and their simulated seconds).

    A stretch is a run of recorded graph ticks at which the robot is braked (a graph message the
    recorder missed does not break it); its length is last - first + 1 ticks of the world's dt.
    """
    dt = tick_scenario(rp).timing.dt
    g_ticks, b_tick, b_id = braked_entries(rp) if entries is None else entries
    robots: dict[str, dict] = {}
    pos = np.searchsorted(g_ticks, b_tick)
    for r in np.unique(b_id).tolist():
        p = np.unique(pos[b_id == r])  # few robots are ever braked: one pass each
        cut = np.flatnonzero(np.diff(p) != 1)
        first, last = np.concatenate([[0], cut + 1]), np.concatenate([cut, [p.size - 1]])
        span = g_ticks[p[last]] - g_ticks[p[first]] + 1
        robots[str(r)] = {
            "ticks": int(p.size), "longest_s": float(span.max() * dt), "stretches": int(first.size),
            "first_tick": int(g_ticks[p[0]]), "last_tick": int(g_ticks[p[-1]]),
        }
    total = sum(v["ticks"] for v in robots.values())
    return {"robots": robots, "total_ticks": total, "total_s": total * dt}
