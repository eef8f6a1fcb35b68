"""The whole flock in one process, vectorised over robots: what N ``Brain``s and the world do in lockstep.

Each tick k models ARCHITECTURE.md's information model exactly, with directed edge arrays
sorted by (owner, neighbour id) and a per-robot ``started`` flag standing in for N ``Brain``s;
with ``[controller] kind = "robust"`` the neighbours' states are extrapolated to t_k and the
commands clamped as the robots' ``RobustMemory`` does; with ``[faults]`` the radio is modelled pair by
pair (``world.sim_radio``: the robots' own keyed fates, inboxes and memories).

The candidate pairs come from a Verlet list (cell-list search with cutoff R + skin, rebuilt
only when the robots have moved far enough for a pair outside it to come within R), so a step
costs O(N) and 10,000 robots are practical. With a ``Recorder`` every tick is written as the
distributed runtime writes it (odom, beta, cmd, graph and status channels). What the world
process does the same way (agents, messages, limits and RK4, tick time) is ``world.tick``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from zflock import faults, keys, protocol
from zflock.agent import control, robust
from zflock.config import LawParams, Scenario
from zflock.errors import ScenarioError
from zflock.layouts import State, initial_state
from zflock.recording import Recorder
from zflock.world import tick
from zflock.world.goals import Goals, GoalTracker, Precondition, check_precondition
from zflock.world.neighbours import pairs_between
from zflock.world.physics import Clipped
from zflock.world.sim_radio import RadioModel
from zflock.world.tick import TickRecord, tick_time_ns

# Verlet skin [m]: a list built with cutoff R + SKIN stays exact until robots have moved SKIN/2
# (about 50 ticks at 1 m/s and dt = 0.01); larger skins mean more candidate pairs per tick.
SKIN = 1.0
# Rebuild a little early: distances carry rounding errors far below this share of the skin.
_SKIN_USE = 0.999


@dataclass(frozen=True)
class SimResult:
    goals: Goals
    precondition: Precondition
    final: State  # X_K: the state at t = duration, after the last tick's commands were applied
    trajectory: np.ndarray | None  # (K, N, 5) x, y, theta, v, w at ticks 0..K-1 (keep_trajectory)
    wall_s: float  # wall time of the tick loop
    steps_per_s: float
    rebuilds: int  # Verlet list rebuilds
    interrupted: bool = False  # stopped (``stop``) before the last tick: the goals are those of the ticks run


class _Candidates:
    """Directed pairs (i, j), i != j, closer than R + skin at the last build, sorted by (i, j).

    Valid for a tick while every robot's current and previous positions are within skin/2 of
    where they were at the build: then a pair outside the list is >= R apart in both the
    lockstep sense (q_i[k] vs q_j[k-1]) and at equal times.
    """

    def __init__(self, n: int, R: float, skin: float) -> None:
        self.n = n
        self.R = R
        self.skin = skin
        self.bx = self.by = None
        self.i = self.j = self.key = np.zeros(0, np.int64)
        # Unordered pairs (i < j) that can hold this tick's minimum distance, or None if the
        # list cannot tell (the flock is spread wider than R everywhere).
        self.close_i: np.ndarray | None = None
        self.close_j: np.ndarray | None = None
        self.close_r: np.ndarray | None = None  # their build distances, ascending
        self.disp = 0.0  # max displacement of the current positions since the build
        self.rebuilds = 0

    def _max_disp(self, x: np.ndarray, y: np.ndarray) -> float:
        return math.sqrt(float(np.max((x - self.bx) ** 2 + (y - self.by) ** 2))) if x.size else 0.0

    def stale(self, x: np.ndarray, y: np.ndarray, xp: np.ndarray, yp: np.ndarray) -> bool:
        """Must the list be rebuilt for current (x, y) and previous (xp, yp) positions?"""
        if self.bx is None:
            return True
        self.disp = self._max_disp(x, y)
        return 2.0 * max(self.disp, self._max_disp(xp, yp)) > _SKIN_USE * self.skin

    def rebuild(self, x: np.ndarray, y: np.ndarray, xp: np.ndarray, yp: np.ndarray) -> None:
        self.bx, self.by = x.copy(), y.copy()
        self.disp = 0.0
        # A robot that jumped further than the skin in one step needs a wider list at once.
        self.skin = max(self.skin, 2.0 * self._max_disp(xp, yp) / _SKIN_USE)
        q = np.stack([x, y], axis=1)
        i, j, r = pairs_between(q, q, self.R + self.skin)
        keep = i != j
        self.i, self.j = i[keep], j[keep]
        self.key = self.i * self.n + self.j
        # Candidates for the minimum distance: unordered pairs by build distance. While the list
        # is valid a pair's distance is within D = 2 * disp (< skin) of its build value, so pairs
        # built more than 2 D above the closest one cannot be the closest, nor can pairs outside
        # the list (>= R + skin at build) once the closest was built below R - skin.
        lower = i < j
        li, lj, lr = i[lower], j[lower], r[lower]
        self.close_i = self.close_j = self.close_r = None
        if lr.size and lr.min() < self.R - self.skin:
            close = np.flatnonzero(lr <= lr.min() + 2.0 * self.skin)
            close = close[np.argsort(lr[close])]
            self.close_i, self.close_j, self.close_r = li[close], lj[close], lr[close]
        self.rebuilds += 1

    def close_pairs(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Unordered pairs (i, j) among which this tick's minimum distance lies, or None if unknown.

        While the list is valid a distance is within 2 disp of its build value, so a pair built
        more than 4 disp above the closest cannot be the closest now (the margin dwarfs rounding).
        """
        if self.close_i is None:
            return None
        m = np.searchsorted(self.close_r, self.close_r[0] + 4.0 * self.disp + 1e-9 * self.skin, "right")
        return self.close_i[:m], self.close_j[:m]


def _pair_min(x: np.ndarray, y: np.ndarray, pairs: tuple[np.ndarray, np.ndarray] | None) -> float | None:
    """min over ``pairs`` of the distance, computed as ``neighbours.min_distance`` does (np.hypot of q_i - q_j)."""
    if pairs is None:
        return None
    i, j = pairs
    return float(np.min(np.hypot(np.take(x, i) - np.take(x, j), np.take(y, i) - np.take(y, j))))


class _Graphs:
    """The N robots' hysteresis graphs: the vectorised state of N ``Brain``s (edges, started)."""

    def __init__(self, n: int, p: LawParams, skin: float) -> None:
        self.p = p
        self.n = n
        self.started = np.zeros(n, dtype=bool)
        self.cand = _Candidates(n, p.R, skin)
        self.was = np.zeros(0, dtype=bool)  # aligned with the candidate list
        self.all_started = False

    def step(self, state: State, prev: State | None) -> tuple[np.ndarray, np.ndarray, tuple, bool]:
        """Tick k's directed edges sorted by (src, dst): src, dst, their (dx, dy, r) offsets
        q_src[k] - q_dst[k-1] (at k = 0, ``prev`` None: q_src[0] - q_dst[0], the t = 0 states
        exchanged before the first command), and whether any edge of tick k-1 is gone."""
        x, y = state.x, state.y
        xp, yp = (x, y) if prev is None else (prev.x, prev.y)
        c = self.cand
        lost = 0
        if c.stale(x, y, xp, yp):
            old_key = c.key[self.was]
            c.rebuild(x, y, xp, yp)
            self.was = np.zeros(c.key.shape, dtype=bool)
            if old_key.size and c.key.size:
                pos = np.minimum(np.searchsorted(c.key, old_key), c.key.size - 1)
                found = c.key[pos] == old_key
                self.was[pos[found]] = True  # a pair that left the list is >= R apart: removed anyway
                lost = int(old_key.size - np.count_nonzero(found))
            else:
                lost = int(old_key.size)
        # Brain's (and speed_law's) arithmetic is q_i - q_j componentwise, then np.hypot -- which
        # is slow (glibc's correctly rounded one), so it is taken only where the edge rule or the
        # laws can tell it from the plain square root (control.near_edge_thresholds, phi_support).
        dx = np.take(x, c.i) - np.take(xp, c.j)
        dy = np.take(y, c.i) - np.take(yp, c.j)
        r = np.sqrt(dx * dx + dy * dy)
        _exact(r, dx, dy, control.near_edge_thresholds(r, self.p))
        if self.all_started:
            present = control.hysteresis_edges(self.was, r, np.False_, self.p)
        else:
            present = control.hysteresis_edges(self.was, r, ~np.take(self.started, c.i), self.p)
            self.started[c.i[r < self.p.R]] = True
            self.all_started = bool(self.started.all())
        removed = lost > 0 or bool(np.any(self.was & ~present))
        self.was = present
        e = np.flatnonzero(present)
        dx, dy, r = np.take(dx, e), np.take(dy, e), np.take(r, e)
        _exact(r, dx, dy, control.phi_support(r, self.p))
        return np.take(c.i, e), np.take(c.j, e), (dx, dy, r), removed


def _exact(r: np.ndarray, dx: np.ndarray, dy: np.ndarray, where: np.ndarray) -> None:
    """r[where] = np.hypot(dx, dy)[where], in place, paying for hypot only there."""
    idx = np.flatnonzero(where)
    r[idx] = np.hypot(np.take(dx, idx), np.take(dy, idx))


class _TickWriter:
    """Writes one tick as the distributed runtime does: beta before odom, then cmd, then graph."""

    def __init__(self, rec: Recorder, run: str, n: int, ticks: int) -> None:
        self.rec = rec
        self.run = run
        self.n = n
        self.ticks = ticks
        self.odom = [keys.odom(run, i) for i in range(n)]
        self.beta = [keys.beta(run, i) for i in range(n)]
        self.cmd = [keys.cmd(run, i) for i in range(n)]
        self.graph = keys.graph(run)
        self.status_key = keys.status(run)

    def status(self, state: str, tick: int, t_ns: int) -> None:
        msg = protocol.WorldStatus(
            run=self.run, tick=tick, t_ns=t_ns, state=state, ticks=self.ticks, alive=list(range(self.n)), wall_ns=time.time_ns()
        )
        self.rec.write(self.status_key, msg)

    def tick(self, r: TickRecord) -> None:
        rec = self.rec
        betas, odoms = tick.robot_messages(self.run, r.k, r.t_ns, r.state, r.applied, r.sensed)
        for i, msg in betas.items():
            rec.write(self.beta[i], msg)
        for key, msg in zip(self.odom, odoms):
            rec.write(key, msg)
        for key, msg in zip(self.cmd, tick.command_messages(self.run, r.k, r.t_ns, r.cmd, r.src, r.dst, r.sensed)):
            rec.write(key, msg)
        rec.write(self.graph, tick.graph_message(self.run, r.k, r.t_ns, r.src, r.dst))


class _Flock:
    """The N robots' controllers at once: their graphs and the laws' inputs that never change."""

    def __init__(self, scn: Scenario) -> None:
        self.p = scn.params
        n = scn.robots
        self.graphs = _Graphs(n, self.p, SKIN)
        self.obstacles = tick.Obstacles(scn)
        self.is_leader = np.zeros(n, dtype=bool)
        if scn.leader is not None:
            self.is_leader[scn.leader.id] = True
        self.v_r = scn.leader.v_r if scn.leader is not None else 0.0
        # [controller] kind = "robust" as N Brains run it in lockstep on a perfect radio: each
        # neighbour's tick k-1 state always arrives, so the memory holds exactly it (its TTL never
        # matters), extrapolated to t_k (mechanisms 1-3), and the commands are clamped (mechanism 4).
        self.bounds = robust.command_bounds(scn) if scn.controller.kind == "robust" else None
        # [faults]: every pair's link, inbox and memory, message for message as the robots have them.
        self.radio = RadioModel(scn) if scn.faults is not None and _faulty(scn.faults) else None

    def decide(
        self, state: State, prev: State | None, t_ns: int, applied: Clipped, prev_t_ns: int = 0, k: int = 0
    ) -> tuple[tick.Sensed, control.Commands, np.ndarray, np.ndarray, bool]:
        """Tick k's agents, commands, directed edges src -> dst and whether an edge of tick k-1 is gone."""
        p = self.p
        t = t_ns * 1e-9
        q = state.q
        sensed = self.obstacles.sense(state, applied.u, q)
        if self.radio is not None:
            nb, src, dst, removed = self.radio.step(k, t_ns, state)
            cmd = control.commands(
                theta=state.theta, v=state.v, w=state.w, q=q, owner=src, q_nb=np.stack([nb.x, nb.y], axis=1),
                theta_nb=nb.theta, v_nb=nb.v, beta_owner=sensed.owner, beta=sensed.agents,
                theta_r=p.theta_r + p.theta_r_rate * t, theta_r_rate=p.theta_r_rate, is_leader=self.is_leader, v_r=self.v_r, p=p,
            )
            if self.bounds is not None:
                cmd = _clamped(cmd, sensed, self.bounds, state.x.size)
            return sensed, cmd, src, dst, removed
        if self.bounds is not None and prev is not None:
            # RobustMemory.neighbours_at: the state of t_{k-1} propagated by (t_k - t_{k-1}) * 1e-9 s.
            x, y, theta = robust.propagate(prev.x, prev.y, prev.theta, prev.v, prev.w, (t_ns - prev_t_ns) * 1e-9)
            prev = State(x, y, theta, prev.v, prev.w)
        src, dst, offset, removed = self.graphs.step(state, prev)
        nb = prev if prev is not None else state  # k = 0: the neighbours' tick-0 states
        cmd = control.commands(
            theta=state.theta,
            v=state.v,
            w=state.w,
            q=q,
            owner=src,
            q_nb=None,  # nb_offset carries q - q_nb
            theta_nb=np.take(nb.theta, dst),
            v_nb=np.take(nb.v, dst),
            beta_owner=sensed.owner,
            beta=sensed.agents,
            theta_r=p.theta_r + p.theta_r_rate * t,
            theta_r_rate=p.theta_r_rate,
            is_leader=self.is_leader,
            v_r=self.v_r,
            p=p,
            nb_offset=offset,
        )
        if self.bounds is not None:
            cmd = _clamped(cmd, sensed, self.bounds, state.x.size)
        return sensed, cmd, src, dst, removed


def _faulty(f) -> bool:
    """Does a ``[faults]`` table change what any robot hears?"""
    return faults.levels(f, "lockstep").active or bool(f.partitions)


def _clamped(cmd: control.Commands, sensed: tick.Sensed, b: robust.CommandBounds, n: int) -> control.Commands:
    """``robust.clamp`` of every robot's command at once, its feed-forward the mean theta'' of its agents
    (``robust.feedforward``: summed in agent order, as the law's ``obstacle_mean``)."""
    count = np.bincount(sensed.owner, minlength=n)
    ff = np.abs(np.bincount(sensed.owner, weights=sensed.agents.theta_ddot, minlength=n) / np.maximum(count, 1))
    tau_lim = b.tau + np.where(np.isfinite(ff), np.minimum(ff, b.feedforward), b.feedforward)
    u = np.where(np.isfinite(cmd.u), np.clip(cmd.u, -b.u, b.u), 0.0)
    tau = np.where(np.isfinite(cmd.tau), np.clip(cmd.tau, -tau_lim, tau_lim), 0.0)
    return cmd._replace(u=u, tau=tau)


def _start(scn: Scenario, run: str) -> tuple[State, Precondition]:
    """X_0 and the theorem's precondition (warnings on stderr); refuses a run of no tick."""
    keys.check_run(run)
    if scn.ticks < 1:
        raise ScenarioError(f"{scn.name}: duration {scn.timing.duration} s is shorter than one tick of {scn.timing.dt} s")
    state = initial_state(scn)
    pre = check_precondition(scn, state)
    for w in pre.warnings:
        print(f"zflock sim: warning: {w}", file=sys.stderr)
    return state, pre


def simulate(
    scn: Scenario,
    *,
    recorder: Recorder | None = None,
    run: str = "sim",
    progress: bool = False,
    keep_trajectory: bool = False,
    stop: Callable[[], bool] | None = None,
) -> SimResult:
    """Run ``scn`` for ``scn.ticks`` ticks; goals, precondition, final state, optional trajectory.

    ``stop`` is asked before each tick; once it says True the run ends there (``interrupted``), the
    recording (if any) says "aborted", and the result holds the ticks simulated so far.
    """
    n, ticks, dt = scn.robots, scn.ticks, scn.timing.dt
    state, pre = _start(scn, run)
    tracker = GoalTracker(scn, pre)
    flock = _Flock(scn)
    writer = _TickWriter(recorder, run, n, ticks) if recorder is not None else None
    traj = np.empty((ticks, n, 5)) if keep_trajectory else None
    applied = tick.nothing_applied(n)  # over the last step (after limits)
    prev: State | None = None
    if writer:
        writer.status("running", 0, 0)
    t0 = time.perf_counter()
    done = 0
    for k in tqdm(range(ticks), disable=not progress, unit="tick", file=sys.stderr, dynamic_ncols=True):
        if stop is not None and stop():
            break
        t_ns = tick_time_ns(k, dt)
        sensed, cmd, src, dst, removed = flock.decide(state, prev, t_ns, applied, tick_time_ns(k - 1, dt) if k else 0, k)
        tracker.update(
            k, t_ns, state, cmd.u, cmd.tau, src, dst,
            beta_theta_ddot=sensed.agents.theta_ddot,
            clipped_u=int(np.count_nonzero(applied.u_clipped)),
            clipped_tau=int(np.count_nonzero(applied.tau_clipped)),
            edges_removed=removed,
            d_min=_pair_min(state.x, state.y, flock.graphs.cand.close_pairs()),
        )
        if writer:
            writer.tick(TickRecord(k, t_ns, state, applied, sensed, cmd, src, dst))
        if traj is not None:
            traj[k] = np.stack(state, axis=1)
        prev = state
        state, applied = tick.step(state, cmd.u, cmd.tau, scn.limits, dt)
        done = k + 1
    wall = time.perf_counter() - t0
    interrupted = done < ticks
    if writer:
        writer.status("aborted" if interrupted else "done", done, tick_time_ns(done, dt))
    return SimResult(
        goals=tracker.result(),
        precondition=pre,
        final=state,
        trajectory=traj if traj is None or not interrupted else traj[:done],
        wall_s=wall,
        steps_per_s=done / wall if wall > 0 else math.inf,
        rebuilds=flock.graphs.cand.rebuilds,
        interrupted=interrupted,
    )
