"""A recording as per-tick numpy arrays: the ``Replay`` that goals, communication statistics and plots read.

Speed: payloads come per chunk from ``Recording.iter_chunks``; each channel is decoded by a
msgspec decoder of a *view* of its message type (the fields analysis needs, with their protocol
types, built from ``zflock.protocol``'s Structs) and turned into per-tick numpy arrays.
"""

from __future__ import annotations

import itertools
import math
import sys
from collections import Counter
from dataclasses import dataclass
from operator import attrgetter
from typing import Literal

import msgspec
import numpy as np
from tqdm import tqdm

from zflock import keys, protocol
from zflock.config import Scenario
from zflock.errors import RecordingError
from zflock.layouts import State
from zflock.recording import Recording

BLOCK_VALUES = 4_000_000  # array elements per block of vectorised work (bounds memory)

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
        self.dec = {
            kind: msgspec.json.Decoder(_view(t, (*c.scalars, *c.lists, *(("agents",) if kind == "beta" else ())), run, agents=list[_BetaAgent]))
            for kind, (t, c) in spec.items()
        }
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


def _read(rec: Recording, topics: _Topics, *, progress: bool) -> tuple[_Decoded, Counter[str]]:
    """Every chunk of ``rec`` through the decoders of the channels analysis uses; messages counted per topic."""
    info = rec.info
    kind_of = {
        topics.odom: "odom", topics.cmd: "cmd", topics.beta: "beta", topics.graph: "graph", topics.state: "state",
        topics.rx: "rx", topics.status: "status", topics.health: "health",
    }
    dec = _Decoded(info.run, info.robots, comm=info.mode != "sim")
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
    return dec, counts


def load(rec: Recording, *, progress: bool = False) -> Replay:
    """Read and decode ``rec`` into a Replay; RecordingError if it holds no readable odometry."""
    info = rec.info
    scn = info.scenario()
    n = info.robots
    topics = _Topics(info.run)
    dec, counts = _read(rec, topics, progress=progress)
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


def state_at(rp: Replay, k: int, ids: np.ndarray) -> State:
    return State(rp.x[k, ids], rp.y[k, ids], rp.theta[k, ids], rp.v[k, ids], rp.w[k, ids])
