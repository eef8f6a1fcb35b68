"""A recording as per-tick numpy arrays: the ``Replay`` that goals, communication statistics and plots read.

Speed: payloads come per chunk from ``Recording.iter_chunks``; each channel is decoded by a
msgspec decoder of a *view* of its message type (the fields analysis needs, with their protocol
types, built from ``zflock.protocol``'s Structs) and turned into per-tick numpy arrays.

Validation on read (the recorder stores what it receives undecoded): a message is refused, counted
in ``bad`` by kind and reason, if it does not decode, names a robot outside the run, has non-finite
numbers or unequal lists, or (distributed runs) fails ``nodes.plausibility``'s stateless checks.
A run in several parts (``recording.parts``) is read as one: what an earlier part holds is taken
once (``duplicates``); the odometry ticks no part holds are the ``gaps``.
"""

from __future__ import annotations

import math
import sys
from collections import Counter
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from zflock.config import Scenario
from zflock.errors import RecordingError
from zflock.layouts import State
from zflock.recording import Recording
from zflock.recording.parts import later_copies, recording_gaps
from zflock.tools.analysis.decode import Decoded, Topics

BLOCK_VALUES = 4_000_000  # array elements per block of vectorised work (bounds memory)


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
    rx_tick: np.ndarray  # (M,) per rx log (a command's rx lists, or an older file's RxLog): the tick its robot computed
    rx_id: np.ndarray
    rx_recv: np.ndarray  # (F,) per rx log entry: receiver, sender, the state's tick, age at receive
    rx_sender: np.ndarray
    rx_recv_tick: np.ndarray  # (F,) per rx log entry: the tick of the command it was taken in for
    rx_sender_tick: np.ndarray
    rx_age_ns: np.ndarray
    staleness: np.ndarray  # (U,) cmd tick - neighbour tick, per neighbour state used
    commands_missing: int  # gaps in each robot's command seq (see seq_gaps)
    parts: int = 1  # files the run was recorded in (a restarted recorder: recording.parts)
    gaps: list[tuple[int, int]] | None = None  # (first, last) odometry ticks no part holds (recording gaps)
    duplicates: dict[str, int] | None = None  # per kind: messages of a later part that an earlier part held (taken once)
    graph_tick: np.ndarray | None = None  # (G,) each graph message's tick
    braked_tick: np.ndarray | None = None  # (B,) per robot braked at a graph tick (Graph.braked): the tick, the robot
    braked_id: np.ndarray | None = None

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


def _read(rec: Recording, topics: Topics, *, progress: bool) -> tuple[Decoded, Counter[str]]:
    """Every chunk of ``rec`` through the decoders of the channels analysis uses; messages counted per topic."""
    info = rec.info
    kind_of = {
        topics.odom: "odom", topics.cmd: "cmd", topics.beta: "beta", topics.graph: "graph", topics.state: "state",
        topics.rx: "rx", topics.status: "status", topics.health: "health",
    }
    # Stateless plausibility only for what came over the network (a sim's own file is its truth).
    dec = Decoded(info.run, info.robots, comm=info.mode != "sim", scn=None if info.mode == "sim" else info.scenario())
    counts: Counter[str] = Counter()
    done = 0
    with tqdm(total=rec.size, unit="B", unit_scale=True, disable=not progress, file=sys.stderr, desc="reading", dynamic_ncols=True) as bar:
        for batch in rec.iter_chunks():
            for topic, payloads in batch.payloads.items():
                counts[topic] += len(payloads)
                kind = kind_of.get(topic)
                if kind is not None:
                    dec.take(kind, payloads, batch.part)
            bar.update(batch.end_offset - done)
            done = batch.end_offset
        bar.update(bar.total - done)  # the summary section after the last chunk
    return dec, counts


def load(rec: Recording, *, progress: bool = False) -> Replay:
    """Read and decode ``rec`` into a Replay; RecordingError if it holds no readable odometry."""
    info = rec.info
    scn = info.scenario()
    n = info.robots
    topics = Topics(info.run)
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
    braked = np.array(dec.braked, dtype=np.int64).reshape(-1, 2)
    g_ptr = np.concatenate([[0], np.cumsum(gr["src_len"])]).astype(np.int64)
    graph_of_tick = _latest_at(ticks, gr["tick"], np.zeros(gr["tick"].size, np.int64), 1)[:, 0]

    be = dec.finish("beta")
    beta_max = np.full(t_count, -math.inf)
    if be["tick"].size:
        pos = np.minimum(np.searchsorted(ticks, be["tick"]), t_count - 1)
        hit = ticks[pos] == be["tick"]  # agents of a tick without odometry are not on the timeline
        np.maximum.at(beta_max, pos[hit], be["theta_ddot"][hit])

    once = first_of_each(cm["id"], cm["tick"], cm["seq"])  # a command sent again (to a restarted world) counts once
    st, rx = dec.finish("state"), rx_logs(dec.finish("rx"), cm, once)
    staleness = np.zeros(0, np.int64)
    if "neighbour_ticks" in cm:
        staleness = (np.repeat(cm["tick"], cm["neighbour_ticks_len"]) - cm["neighbour_ticks"])[np.repeat(once, cm["neighbour_ticks_len"])]
    return Replay(
        rec=rec, scn=scn, n=n, ticks=ticks, t_ns=t_ns, present=present, **state, u=u, tau=tau,
        clipped_u=clipped_u, clipped_tau=clipped_tau, graph_of_tick=graph_of_tick, g_ptr=g_ptr,
        g_src=gr["src"], g_dst=gr["dst"], beta_max=beta_max,
        counts=dict(counts), bad=dict(dec.bad), first_error=dec.first_error, statuses=dec.status, health=dec.health,
        state_tick=st["tick"], state_id=st["id"], **rx, staleness=staleness, commands_missing=seq_gaps(cm["id"], cm["seq"], cm["part"]),
        parts=len(getattr(rec, "parts", ())) or 1, gaps=recording_gaps(ticks), duplicates=dict(dec.dups),
        graph_tick=gr["tick"], braked_tick=braked[:, 0], braked_id=braked[:, 1],
    )


def rx_logs(legacy: dict[str, np.ndarray], cm: dict[str, np.ndarray], once: np.ndarray) -> dict[str, np.ndarray]:
    """The rx log entries of a run: an older file's ``RxLog`` messages, then the ``rx_*`` lists of the
    commands ``once`` (M,) marks (each command once: a robot sends one again to a restarted world).

    -> the Replay's ``rx_*`` fields: per log (M,) ``rx_tick``, ``rx_id``; per entry (F,) the rest.
    """
    logs = [(legacy["tick"], legacy["id"], legacy["senders_len"], legacy["senders"], legacy["sender_ticks"], legacy["age_ns"])]
    if "rx_senders" in cm:
        entry = np.repeat(once, cm["rx_senders_len"])
        logs.append((cm["tick"][once], cm["id"][once], cm["rx_senders_len"][once], cm["rx_senders"][entry],
                     cm["rx_sender_ticks"][entry], cm["rx_age_ns"][entry]))
    tick, rid, lens, sender, sender_tick, age = (np.concatenate(c) for c in zip(*logs))
    return {
        "rx_tick": tick, "rx_id": rid, "rx_recv": np.repeat(rid, lens), "rx_recv_tick": np.repeat(tick, lens),
        "rx_sender": sender, "rx_sender_tick": sender_tick, "rx_age_ns": age,
    }


def first_of_each(*key_cols: np.ndarray) -> np.ndarray:
    """(M,) True for the first message in file order of each key (its values in ``key_cols``, each (M,))."""
    return ~later_copies(np.arange(key_cols[0].size), list(key_cols))  # each message its own "part": file order


def seq_gaps(ids: np.ndarray, seqs: np.ndarray, parts: np.ndarray | None = None) -> int:
    """Commands a robot sent that the recording lacks: the seq numbers skipped between consecutive
    commands of one robot, in file order. ids, seqs: (M,) -> int.

    Realtime traffic DROPs under congestion (the recorder's link included), so this is how a loss
    shows; in lockstep (seq = tick) it counts the ticks a robot was dead. A restarted robot's
    seq starting again lower is not a gap. With ``parts`` (M,) (the file of each command), a
    step from one part to the next is the recorder's gap, not the robot's: not counted.
    """
    order = np.argsort(ids, kind="stable")
    s, same = seqs[order], ids[order][1:] == ids[order][:-1]
    if parts is not None:
        p = parts[order]
        same &= p[1:] == p[:-1]
    step = np.diff(s)
    return int(np.sum((step - 1)[same & (step > 1)]))


def state_at(rp: Replay, k: int, ids: np.ndarray) -> State:
    return State(rp.x[k, ids], rp.y[k, ids], rp.theta[k, ids], rp.v[k, ids], rp.w[k, ids])
