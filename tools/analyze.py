"""``zflock analyze RUN.mcap``: goals, communication statistics and plots of a run from its recording alone.

The goals are recomputed the way the run computed them, so ``zflock sim --json`` and this give
the same numbers for the same run: the scenario is rebuilt from the recorded TOML, the theorem's
precondition is checked on the tick-0 odometry, and ``world.goals.GoalTracker`` is fed once per
odometry tick k with the true states of tick k, per robot the latest computed command with tick
<= k (in lockstep exactly tick k's; realtime commands are asynchronous), the latest graph with
tick <= k, the projection agents of tick k and the clip flags of the tick-k odometry. A robot
without odometry at a tick (dead, or missed by the recorder) is left out of that tick.

Speed: payloads come per chunk from ``Recording.iter_chunks``; each channel is decoded by a
msgspec decoder of a *view* of its message type (the fields analysis needs, with their protocol
types, built from ``zflock.protocol``'s Structs) and turned into per-tick numpy arrays; the
minimum distance and "no edge removed" hints spare the tracker its per-tick searches.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from collections import Counter
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np
from tqdm import tqdm

from zflock import keys, protocol
from zflock.config import Scenario
from zflock.errors import RecordingError
from zflock.world.goals import (
    Goals,
    GoalTracker,
    Precondition,
    check_precondition,
    goals_table,
)
from zflock.recording import Recording, invalid_topic, open_recording
from zflock.layouts import State


ALL_PAIRS_MAX_ROBOTS = 200  # up to this many robots the per-tick minimum distance is one vectorised pass
_BLOCK_VALUES = 4_000_000  # array elements per block of vectorised work (bounds memory)


# --------------------------------------------------------------------------- decoding


def _view(t: type[protocol.Message], names: tuple[str, ...], run: str, **types: object) -> type[msgspec.Struct]:
    """A Struct that decodes only ``names`` of ``t`` (protocol types and defaults; ``types`` overrides), checking tag and run."""
    fields = {f.name: f for f in msgspec.structs.fields(t)}
    spec: list[tuple] = []
    for name in names:
        f = fields[name]
        typ = types.get(name, f.type)
        if f.required:
            spec.append((name, typ))
        elif f.default_factory is not msgspec.NODEFAULT:
            spec.append((name, typ, msgspec.field(default_factory=f.default_factory)))
        else:
            spec.append((name, typ, f.default))
    spec.append(("run", Literal[run]))
    return msgspec.defstruct(f"{t.__name__}View", spec, kw_only=True, tag_field="type", tag=t.__struct_config__.tag)


_BetaAgent = msgspec.defstruct("ProjectionAgentView", [("theta_ddot", float)])


class _Topics:
    def __init__(self, run: str) -> None:
        self.odom = keys.channel(keys.odom(run, 0))
        self.cmd = keys.channel(keys.cmd(run, 0))
        self.beta = keys.channel(keys.beta(run, 0))
        self.rx = keys.channel(keys.rx(run, 0))
        self.state = keys.channel(keys.state(run, (0, 0), 0))
        self.graph = keys.graph(run)
        self.status = keys.status(run)
        self.health = keys.channel(keys.health(run, "node"))


def _max_abs_theta_ddot(ms: list) -> np.ndarray:
    return np.fromiter((max((abs(a.theta_ddot) for a in m.agents), default=-math.inf) for m in ms), float, len(ms))


class _Columns:
    """One channel's messages as numpy columns, appended chunk by chunk; list fields flattened with lengths."""

    def __init__(self, scalars: dict[str, type], lists: tuple[str, ...] = (), derived: dict | None = None) -> None:
        self.scalars = scalars
        self.lists = lists
        self.derived = derived or {}
        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in (*scalars, *lists, *self.derived)}
        self.len_parts: dict[str, list[np.ndarray]] = {k: [] for k in lists}

    def add(self, ms: list) -> None:
        m = len(ms)
        for name, dtype in self.scalars.items():
            self.parts[name].append(np.fromiter(map(attrgetter(name), ms), dtype, m))
        for name in self.lists:
            values = list(map(attrgetter(name), ms))
            self.len_parts[name].append(np.fromiter(map(len, values), np.int64, m))
            self.parts[name].append(np.fromiter(itertools.chain.from_iterable(values), np.int64))
        for name, fn in self.derived.items():
            self.parts[name].append(fn(ms))

    def finish(self, kind: str, n: int, bad: Counter) -> dict[str, np.ndarray]:
        """Columns without the messages naming a robot >= n, with non-finite numbers, or with unequal parallel lists (counted)."""
        cols = {k: np.concatenate(v) if v else np.zeros(0, self.scalars.get(k, np.int64)) for k, v in self.parts.items()}
        lens = {k: np.concatenate(v) if v else np.zeros(0, np.int64) for k, v in self.len_parts.items()}
        size = next(iter(cols.values())).size if self.scalars else 0
        keep = np.ones(size, dtype=bool)

        def drop(mask: np.ndarray, reason: str) -> None:
            new = mask & keep
            if new.any():
                bad[f"{kind}: {reason}"] += int(new.sum())
                keep[new] = False

        for name, dtype in self.scalars.items():
            if dtype is float:
                drop(~np.isfinite(cols[name]), "non-finite")
        for name in self.derived:  # a maximum: -inf (nothing to take it over) is fine, NaN and +inf are not
            drop(np.isnan(cols[name]) | (cols[name] == math.inf), "non-finite")
        if "id" in cols:
            drop(cols["id"] >= n, f"robot id outside 0..{n - 1}")
        if self.lists:
            first = lens[self.lists[0]]
            for name in self.lists[1:]:
                drop(lens[name] != first, "list lengths differ")
            for name in ("src", "dst", "senders"):
                if name in cols and cols[name].size:
                    owner = np.repeat(np.arange(size), lens[name])
                    drop(np.bincount(owner[cols[name] >= n], minlength=size) > 0, f"robot id outside 0..{n - 1}")
        out = {k: v[keep] for k, v in cols.items() if k not in self.lists}
        for name in self.lists:
            out[name] = cols[name][np.repeat(keep, lens[name])]
            out[f"{name}_len"] = lens[name][keep]
        return out


class _Decoded:
    """Every channel analysis uses, decoded by per-type view decoders into columns; bad messages counted by reason."""

    def __init__(self, run: str, robots: int, comm: bool) -> None:
        self.n = robots
        self.bad: Counter[str] = Counter()
        self.first_error: dict[str, str] = {}
        m = protocol
        i, f, b = np.int64, float, bool
        nb = ("neighbour_ticks",) if comm else ()
        spec = {
            "odom": (m.Odometry, _Columns({"tick": i, "t_ns": i, "id": i, "x": f, "y": f, "theta": f, "v": f, "w": f, "u_clipped": b, "tau_clipped": b})),
            "cmd": (m.Command, _Columns({"tick": i, "id": i, "u": f, "tau": f, "seq": i}, nb)),
            "beta": (m.ProjectionAgents, _Columns({"tick": i, "id": i}, derived={"theta_ddot": _max_abs_theta_ddot})),
            "graph": (m.Graph, _Columns({"tick": i}, ("src", "dst"))),
            "state": (m.RobotState, _Columns({"tick": i, "id": i})),
            "rx": (m.RxLog, _Columns({"tick": i, "id": i}, ("senders", "sender_ticks", "age_ns"))),
        }
        self.columns = {kind: cols for kind, (_t, cols) in spec.items()}
        self.dec = {kind: msgspec.json.Decoder(_view(t, (*c.scalars, *c.lists, *(("agents",) if kind == "beta" else ())), run, agents=list[_BetaAgent])) for kind, (t, c) in spec.items()}
        self.dec["status"] = msgspec.json.Decoder(_view(m.WorldStatus, ("tick", "state", "ticks", "alive", "reason"), run))
        self.dec["health"] = msgspec.json.Decoder(_view(m.Health, ("node", "counters"), run))
        self.status: list = []
        self.health: dict[str, dict[str, int]] = {}

    def take(self, kind: str, payloads: list[bytes]) -> None:
        decode = self.dec[kind].decode
        ms = []
        append = ms.append
        for p in payloads:
            try:
                append(decode(p))
            except (msgspec.ValidationError, msgspec.DecodeError) as exc:
                reason = f"{kind}: {'invalid' if isinstance(exc, msgspec.ValidationError) else 'malformed'}"
                self.bad[reason] += 1
                self.first_error.setdefault(reason, str(exc))
        if kind == "status":
            self.status += ms
        elif kind == "health":
            for h in ms:
                self.health[h.node] = dict(h.counters)
        elif ms:
            self.columns[kind].add(ms)

    def finish(self, kind: str) -> dict[str, np.ndarray]:
        return self.columns[kind].finish(kind, self.n, self.bad)


# --------------------------------------------------------------------------- the replay


@dataclass
class Replay:
    """A recorded run as per-tick arrays; (T,) per odometry tick, (T, N) per tick and robot id."""

    rec: Recording
    scn: Scenario
    n: int
    ticks: np.ndarray  # (T,) odometry ticks, ascending
    t_ns: np.ndarray  # (T,)
    present: np.ndarray  # (T, N) bool: odometry of that robot at that tick
    x: np.ndarray  # (T, N) true state, NaN where absent
    y: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    u: np.ndarray  # (T, N) computed command in force (latest with tick <= k), 0 before a robot's first
    tau: np.ndarray
    clipped_u: np.ndarray  # (T,) robots whose applied u (of the step into tick k) was clipped
    clipped_tau: np.ndarray
    graph_of_tick: np.ndarray  # (T,) index of the graph message in force, -1 if none yet
    g_ptr: np.ndarray  # (G + 1,) graph message g's directed edges are g_src/g_dst[g_ptr[g]:g_ptr[g + 1]]
    g_src: np.ndarray
    g_dst: np.ndarray
    beta_max: np.ndarray  # (T,) max |theta_ddot| over the tick's projection agents, -inf if none
    counts: dict[str, int]  # messages read per topic
    bad: dict[str, int]  # messages dropped while decoding, by reason
    first_error: dict[str, str]
    statuses: list
    health: dict[str, dict[str, int]]
    # communication (distributed runs; empty otherwise): states sent, what each robot took in, staleness at use
    state_tick: np.ndarray  # (S,) per RobotState
    state_id: np.ndarray
    rx_tick: np.ndarray  # (M,) per RxLog: the tick its robot computed
    rx_id: np.ndarray
    rx_recv: np.ndarray  # (F,) per RxLog entry: receiver, sender, the state's tick, age at receive
    rx_sender: np.ndarray
    rx_sender_tick: np.ndarray
    rx_age_ns: np.ndarray
    staleness: np.ndarray  # (U,) cmd tick - neighbour tick, per neighbour state used
    commands_missing: int  # gaps in each robot's command seq (see seq_gaps)

    def edges(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Directed edges (robot ids) in force at tick index k."""
        g = self.graph_of_tick[k]
        if g < 0:
            return self.g_src[:0], self.g_dst[:0]
        a, b = self.g_ptr[g], self.g_ptr[g + 1]
        return self.g_src[a:b], self.g_dst[a:b]


def _latest_at(ticks: np.ndarray, item_tick: np.ndarray, item_key: np.ndarray, keys_n: int) -> np.ndarray:
    """Per (tick index, key): index of the last item (in file order) with that key and item tick <= tick, -1 if none.

    ticks (T,) ascending; item_tick, item_key (M,) -> (T, keys_n).
    """
    out = np.full((ticks.size, keys_n), -1, dtype=np.int64)
    order = np.lexsort((item_tick, item_key))  # by key, then tick; stable, so file order among equals
    bounds = np.searchsorted(item_key[order], np.arange(keys_n + 1))
    for key in range(keys_n):
        idx = order[bounds[key] : bounds[key + 1]]
        if idx.size:
            pos = np.searchsorted(item_tick[idx], ticks, side="right") - 1
            out[:, key] = np.where(pos >= 0, idx[np.maximum(pos, 0)], -1)
    return out


def load(rec: Recording, *, progress: bool = False) -> Replay:
    """Read and decode ``rec`` into a Replay; RecordingError if it holds no readable odometry."""
    info = rec.info
    scn = info.scenario()
    n = info.robots
    topics = _Topics(info.run)
    kind_of = {
        topics.odom: "odom", topics.cmd: "cmd", topics.beta: "beta", topics.graph: "graph", topics.state: "state",
        topics.rx: "rx", topics.status: "status", topics.health: "health",
    }
    dec = _Decoded(info.run, n, comm=info.mode != "sim")
    counts: Counter[str] = Counter()
    done = 0
    with tqdm(total=rec.path.stat().st_size, unit="B", unit_scale=True, disable=not progress, file=sys.stderr, desc="reading", dynamic_ncols=True) as bar:
        for batch in rec.iter_chunks():
            for topic, payloads in batch.payloads.items():
                counts[topic] += len(payloads)
                kind = kind_of.get(topic)
                if kind is not None:
                    dec.take(kind, payloads)
            bar.update(batch.end_offset - done)
            done = batch.end_offset
        bar.update(bar.total - done)  # the summary section after the last chunk

    od = dec.finish("odom")
    if od["tick"].size == 0:
        raise RecordingError(f"{rec.path}: no readable odometry on {topics.odom}" + (f" ({rec.note})" if rec.truncated else ""))
    ticks, tick_idx = np.unique(od["tick"], return_inverse=True)
    t_count = ticks.size
    rid = od["id"]
    present = np.zeros((t_count, n), dtype=bool)
    present[tick_idx, rid] = True
    t_ns = np.zeros(t_count, dtype=np.int64)
    t_ns[tick_idx] = od["t_ns"]
    state = {}
    for c in ("x", "y", "theta", "v", "w"):
        a = state[c] = np.full((t_count, n), np.nan)
        a[tick_idx, rid] = od[c]
    clipped_u = np.bincount(tick_idx, weights=od["u_clipped"], minlength=t_count).astype(np.int64)
    clipped_tau = np.bincount(tick_idx, weights=od["tau_clipped"], minlength=t_count).astype(np.int64)

    cm = dec.finish("cmd")
    at = _latest_at(ticks, cm["tick"], cm["id"], n)
    has = at >= 0
    u = np.zeros((t_count, n))
    tau = np.zeros((t_count, n))
    u[has] = cm["u"][at[has]]
    tau[has] = cm["tau"][at[has]]

    gr = dec.finish("graph")
    g_ptr = np.concatenate([[0], np.cumsum(gr["src_len"])]).astype(np.int64)
    graph_of_tick = _latest_at(ticks, gr["tick"], np.zeros(gr["tick"].size, np.int64), 1)[:, 0]

    be = dec.finish("beta")
    beta_max = np.full(t_count, -math.inf)
    if be["tick"].size:
        pos = np.minimum(np.searchsorted(ticks, be["tick"]), t_count - 1)
        hit = ticks[pos] == be["tick"]  # agents of a tick without odometry are not on the timeline
        np.maximum.at(beta_max, pos[hit], be["theta_ddot"][hit])

    st, rx = dec.finish("state"), dec.finish("rx")
    staleness = np.repeat(cm["tick"], cm["neighbour_ticks_len"]) - cm["neighbour_ticks"] if "neighbour_ticks" in cm else np.zeros(0, np.int64)
    return Replay(
        rec=rec, scn=scn, n=n, ticks=ticks, t_ns=t_ns, present=present, **state, u=u, tau=tau,
        clipped_u=clipped_u, clipped_tau=clipped_tau, graph_of_tick=graph_of_tick, g_ptr=g_ptr,
        g_src=gr["src"], g_dst=gr["dst"], beta_max=beta_max,
        counts=dict(counts), bad=dict(dec.bad), first_error=dec.first_error, statuses=dec.status, health=dec.health,
        state_tick=st["tick"], state_id=st["id"], rx_tick=rx["tick"], rx_id=rx["id"],
        rx_recv=np.repeat(rx["id"], rx["senders_len"]), rx_sender=rx["senders"], rx_sender_tick=rx["sender_ticks"],
        rx_age_ns=rx["age_ns"], staleness=staleness, commands_missing=seq_gaps(cm["id"], cm["seq"]),
    )


def seq_gaps(ids: np.ndarray, seqs: np.ndarray) -> int:
    """Commands a robot sent that the recording lacks: the seq numbers skipped between consecutive
    commands of one robot, in file order. ids, seqs: (M,) -> int.

    Realtime traffic DROPs under congestion (the recorder's link included), so this is how a loss
    shows; in lockstep (seq = tick) it counts the ticks a robot was dead. A restarted robot's
    seq starting again lower is not a gap.
    """
    order = np.argsort(ids, kind="stable")
    s, same = seqs[order], ids[order][1:] == ids[order][:-1]
    step = np.diff(s)
    return int(np.sum((step - 1)[same & (step > 1)]))


# --------------------------------------------------------------------------- goals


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
    step = max(1, _BLOCK_VALUES // i.size)
    for a in range(0, rp.ticks.size, step):
        x, y = rp.x[a : a + step], rp.y[a : a + step]
        r = np.hypot(x[:, i] - x[:, j], y[:, i] - y[:, j])
        out[a : a + step] = np.where(np.isnan(r), math.inf, r).min(axis=1)  # NaN: a robot absent
    return out


def state_at(rp: Replay, k: int, ids: np.ndarray) -> State:
    return State(rp.x[k, ids], rp.y[k, ids], rp.theta[k, ids], rp.v[k, ids], rp.w[k, ids])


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


# --------------------------------------------------------------------------- communication


def _stats(values: np.ndarray, scale: float = 1.0) -> dict[str, float | int]:
    if values.size == 0:
        return {"count": 0}
    v = values.astype(float) * scale
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {"count": int(v.size), "mean": float(v.mean()), "p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(v.max())}


def comm_stats(rp: Replay) -> dict | None:
    """Messages sent/received/lost per robot pair, age at receive, staleness at use; None without state/rx channels.

    A state of robot j at tick t is *expected* at robot i != j when i is within R of j at tick t
    (true positions) and i logged a later tick (it was still computing); it is *lost* when no RxLog
    of i lists (j, t).
    """
    if rp.state_tick.size == 0 and rp.rx_tick.size == 0:
        return None
    n, R = rp.n, rp.scn.params.R
    nn = np.int64(n * n)
    sent = np.bincount(rp.state_id, minlength=n)
    last_rx = np.full(n, -1, dtype=np.int64)
    np.maximum.at(last_rx, rp.rx_id, rp.rx_tick)
    received = np.unique((rp.rx_sender_tick * n + rp.rx_recv) * n + rp.rx_sender)

    pos = np.minimum(np.searchsorted(rp.ticks, rp.state_tick), rp.ticks.size - 1)
    on_timeline = rp.ticks[pos] == rp.state_tick
    s_tick, s_id, s_pos = rp.state_tick[on_timeline], rp.state_id[on_timeline], pos[on_timeline]
    expected_parts = []
    step = max(1, _BLOCK_VALUES // max(n, 1))
    for a in range(0, s_tick.size, step):
        t, j, k = s_tick[a : a + step], s_id[a : a + step], s_pos[a : a + step]
        d = np.hypot(rp.x[k] - rp.x[k, j][:, None], rp.y[k] - rp.y[k, j][:, None])  # (B, N) receivers
        ok = (d < R) & (last_rx[None, :] > t[:, None])
        ok[np.arange(j.size), j] = False
        b, i = np.nonzero(ok)  # NaN distances (absent robots) compare False
        expected_parts.append((t[b] * n + i) * n + j[b])
    expected = np.unique(np.concatenate(expected_parts)) if expected_parts else np.zeros(0, np.int64)
    lost = expected[~np.isin(expected, received, assume_unique=True)]

    def per_pair(codes: np.ndarray) -> np.ndarray:
        return np.bincount(codes % nn, minlength=int(nn)).reshape(n, n)  # [receiver, sender]

    exp_p, lost_p, recv_p = per_pair(expected), per_pair(lost), per_pair(received)
    pairs = [
        {"receiver": int(i), "sender": int(j), "received": int(recv_p[i, j]), "expected": int(exp_p[i, j]), "lost": int(lost_p[i, j])}
        for i, j in zip(*np.nonzero((exp_p > 0) | (recv_p > 0)), strict=True)
    ]
    per_robot = [
        {"id": i, "sent": int(sent[i]), "received": int(recv_p[i].sum()), "expected": int(exp_p[i].sum()), "lost": int(lost_p[i].sum())}
        for i in range(n)
    ]
    dt = tick_scenario(rp).timing.dt
    return {
        "sent": int(sent.sum()),
        "received": int(received.size),
        "expected": int(expected.size),
        "lost": int(lost.size),
        "loss_rate": float(lost.size / expected.size) if expected.size else 0.0,
        "age_ms": _stats(rp.rx_age_ns, 1e-6),
        "staleness_ticks": _stats(rp.staleness),
        "staleness_ms": _stats(rp.staleness, dt * 1e3),
        "per_robot": per_robot,
        "pairs": pairs,
    }


def comm_table(c: dict) -> str:
    lines = [
        (
            f"communication: {c['sent']} states sent, {c['received']} received, "
            f"{c['lost']} lost of {c['expected']} expected within range ({100 * c['loss_rate']:.2f} %)"
        ),
        f"  {'robot':>5} {'sent':>8} {'received':>9} {'expected':>9} {'lost':>6} {'loss %':>7}",
    ]
    for r in c["per_robot"]:
        rate = 100 * r["lost"] / r["expected"] if r["expected"] else 0.0
        lines.append(f"  {r['id']:>5} {r['sent']:>8} {r['received']:>9} {r['expected']:>9} {r['lost']:>6} {rate:>7.2f}")
    worst = sorted((p for p in c["pairs"] if p["lost"]), key=lambda p: -p["lost"])[:5]
    if worst:
        lines.append("  most lost: " + ", ".join(f"{p['sender']}->{p['receiver']} {p['lost']}/{p['expected']}" for p in worst))
    for label, key, unit in (("age at receive", "age_ms", "ms"), ("staleness at use", "staleness_ticks", "ticks")):
        s = c[key]
        if s["count"]:
            lines.append(f"  {label} ({unit}): p50 {s['p50']:.3g}  p95 {s['p95']:.3g}  p99 {s['p99']:.3g}  max {s['max']:.3g}  (n = {s['count']})")
    return "\n".join(lines)


# --------------------------------------------------------------------------- the command


@dataclass
class Analysis:
    replay: Replay
    goals: Goals
    precondition: Precondition
    comm: dict | None
    d_min: np.ndarray | None  # (T,) per tick, if computed vectorised

    def recording_info(self) -> dict:
        rec, rp = self.replay.rec, self.replay
        last = rp.statuses[-1] if rp.statuses else None
        return {
            "path": str(rec.path),
            "run": rec.info.run,
            "mode": rec.info.mode,
            "scenario": rp.scn.name,
            "seed": rec.info.seed,
            "host": rec.info.host,
            "zflock_version": rec.info.version,
            "truncated": rec.truncated,
            "note": rec.note,
            "corrupt_chunks": rec.corrupt_chunks,
            "undecodable": dict(rp.bad),
            "invalid_samples": rp.counts.get(invalid_topic(rec.info.run), 0),
            "messages": rp.counts,
            "recorder": rec.summary,
            "first_tick": int(rp.ticks[0]),
            "commands_missing": rp.commands_missing,
            "status": None if last is None else {"state": last.state, "tick": last.tick, "reason": last.reason},
        }

    def as_json(self) -> dict:
        out = msgspec.to_builtins(self.goals)
        out["precondition"] = msgspec.to_builtins(self.precondition)
        out["scenario"] = self.replay.scn.name
        out["seed"] = self.replay.rec.info.seed
        out["recording"] = self.recording_info()
        out["comm"] = self.comm
        out["health"] = self.replay.health
        return out


def analyze(path: str | Path, *, progress: bool = False) -> Analysis:
    """Everything ``zflock analyze`` reports about one recording."""
    rec = open_recording(path)
    rp = load(rec, progress=progress)
    d_min = min_distances(rp)
    g, pre = goals(rp, d_min)
    return Analysis(rp, g, pre, comm_stats(rp), d_min)


def report(a: Analysis) -> str:
    info = a.recording_info()
    lines = [f"{info['path']}: run {info['run']!r} ({info['mode']}), scenario {info['scenario']!r}, seed {info['seed']}"]
    if info["truncated"]:
        lines.append(f"WARNING: {info['note']}; analysed up to the last complete chunk")
    if info["corrupt_chunks"]:
        lines.append(f"WARNING: {info['corrupt_chunks']} corrupt chunks skipped")
    if info["undecodable"]:
        lines.append("WARNING: messages dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(info["undecodable"].items())))
        for reason, err in sorted(a.replay.first_error.items()):
            lines.append(f"  first {reason}: {err}")
    if info["invalid_samples"]:
        lines.append(f"note: the recorder kept {info['invalid_samples']} invalid samples on {invalid_topic(info['run'])}")
    if info["recorder"] and info["recorder"]["drops"]:
        lines.append("note: recorder drops: " + ", ".join(f"{k} {v}" for k, v in sorted(info["recorder"]["drops"].items())))
    if info["first_tick"] != 0:
        lines.append(f"note: odometry starts at tick {info['first_tick']}; the precondition is checked there")
    if info["commands_missing"]:
        what = "dropped in transit or robots dead" if info["mode"] == "realtime" else "ticks at which robots were dead"
        lines.append(f"note: {info['commands_missing']} commands missing from the recording (gaps in command seq: {what})")
    if info["status"] and info["status"]["state"] != "done":
        lines.append(f"note: last world status {info['status']['state']} {info['status']['reason']}".rstrip())
    for w in a.precondition.warnings:
        lines.append(f"warning: {w}")
    lines.append(goals_table(a.goals, title=f"{info['scenario']} (seed {info['seed']})"))
    if a.comm is not None:
        lines.append(comm_table(a.comm))
    for node, counters in sorted(a.replay.health.items()):
        nonzero = {k: v for k, v in counters.items() if v}
        if nonzero:
            lines.append(f"health {node}: " + ", ".join(f"{k} {v}" for k, v in sorted(nonzero.items())))
    return "\n".join(lines)


_COMPARED = ("t_heading_s", "t_speed_s", "d_min", "connected", "max_abs_u", "max_abs_tau", "bound_u", "bound_tau",
             "obstacle_clearance", "robots", "ticks", "precondition_ok", "v1_0", "collisions", "obstacle_contacts",
             "clips_u", "clips_tau", "duration_s")


def deltas(a: Goals, b: Goals) -> dict[str, float | None]:
    """b - a per numeric goal (None where either is missing; booleans as 0/1)."""
    out: dict[str, float | None] = {}
    for name in _COMPARED:
        va, vb = getattr(a, name), getattr(b, name)
        out[name] = None if va is None or vb is None else float(vb) - float(va)
    return out


def compare_table(a: Analysis, b: Analysis) -> str:
    d = deltas(a.goals, b.goals)

    def fmt(v: object) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return str(v)
        if isinstance(v, int):
            return str(v)
        return f"{v:.4g}"

    ga, gb = msgspec.to_builtins(a.goals), msgspec.to_builtins(b.goals)
    width = max(map(len, _COMPARED))
    lines = [f"A = {a.replay.rec.path}", f"B = {b.replay.rec.path}", f"  {'goal':<{width}} {'A':>12} {'B':>12} {'B - A':>12}"]
    for name in _COMPARED:
        lines.append(f"  {name:<{width}} {fmt(ga[name]):>12} {fmt(gb[name]):>12} {fmt(d[name]):>12}")
    if a.comm is not None and b.comm is not None:
        lines.append(f"  {'loss rate':<{width}} {a.comm['loss_rate']:>12.4g} {b.comm['loss_rate']:>12.4g} {b.comm['loss_rate'] - a.comm['loss_rate']:>12.4g}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", nargs="?", metavar="RUN.mcap", help="the recording to analyse")
    p.add_argument("--json", action="store_true", help="print the goals (top level), recording, comm and health as JSON")
    p.add_argument("--plots", metavar="DIR", type=Path, help="write the paper's figures (PNG) and an animation (GIF) here")
    p.add_argument("--compare", nargs=2, metavar=("A.mcap", "B.mcap"), type=Path, help="two runs side by side: goals and deltas")


def run(args: argparse.Namespace) -> int:
    if (args.recording is None) == (args.compare is None):
        print("zflock analyze: error: give one RUN.mcap or --compare A.mcap B.mcap", file=sys.stderr)
        return 2
    progress = not args.json and sys.stderr.isatty()
    if args.compare:
        a, b = (analyze(p, progress=progress) for p in args.compare)
        if args.json:
            print(msgspec.json.encode({"a": a.as_json(), "b": b.as_json(), "delta": deltas(a.goals, b.goals)}).decode())
        else:
            print(compare_table(a, b))
        if args.plots:
            from zflock.tools import plots

            written = plots.compare_plots(a, b, args.plots)
            if not args.json:
                print(f"plots: {len(written)} files in {args.plots}")
        return 0
    a = analyze(args.recording, progress=progress)
    if args.json:
        print(msgspec.json.encode(a.as_json()).decode())
    else:
        print(report(a))
    if args.plots:
        from zflock.tools import plots

        written = plots.write_plots(a, args.plots, progress=progress)
        if not args.json:
            print(f"plots: {len(written)} files in {args.plots}")
    return 0
