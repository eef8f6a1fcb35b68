"""What N robots' radios, inboxes and brains make of a faulty radio in lockstep, all pairs at once.

``world.sim`` uses this instead of its exact-pair neighbour search when a scenario has a
``[faults]`` table: every directed pair (receiver i, sender j) is a ``faults.Link``, and every fate
is the same keyed draw the robot's link makes (``faults.units`` is ``faults.unit`` for arrays), so
the model follows a real lockstep run message for message (ARCHITECTURE.md, "Radio faults"):

- the t = 0 states are the start handshake: never faulted;
- the state of tick t (t >= 1) is cut by a radio partition (by its t_ns), or lost (independent,
  burst chain stepped per tick and restarted per ``faults.BLOCK``), or due at t + delay + jitter;
  a reordered one waits until a later state of its link is delivered, or ``hold`` past its due;
- the command of tick k takes what was delivered by k - 1: the newest such state per sender, if
  it is newer than the one the last command used (``LockstepInbox.take``);
- plain: the states taken at this command are the neighbours (a silent one is absent, its edge
  gone); robust: the newest taken state per sender within the TTL, propagated to t_k
  (``RobustMemory``); then the hysteresis rule with each receiver's ``was`` and ``started``
  (``Brain.decide``).

A robot hears only the senders in its subscribed grid cells (R + margin); the model hears every
sender. The difference never reaches a law: a state from beyond R + margin is no edge for the
plain law, and the robust memory's extrapolation (at most its TTL) would have to cross the margin.
Dense pairs: O(N^2 W) per tick (W: the longest a state can wait), meant for the paper's flock
sizes; refused beyond ``MAX_ROBOTS``.
"""

from __future__ import annotations

import numpy as np

from zflock import faults
from zflock.agent import control, robust
from zflock.config import Scenario
from zflock.errors import ScenarioError
from zflock.layouts import State
from zflock.world.tick import tick_time_ns

MAX_ROBOTS = 400


class Taken:
    """Per receiver i and sender j, the state the brain is handed at this command (arrays over the used pairs)."""

    def __init__(self, i: np.ndarray, j: np.ndarray, x: np.ndarray, y: np.ndarray, theta: np.ndarray, v: np.ndarray) -> None:
        self.i, self.j, self.x, self.y, self.theta, self.v = i, j, x, y, theta, v


class RadioModel:
    """The flock's links, inboxes, robust memories and hysteresis graphs under ``scn.faults``."""

    def __init__(self, scn: Scenario) -> None:
        n = scn.robots
        if n > MAX_ROBOTS:
            raise ScenarioError(f"{scn.name}: zflock sim models [faults] for at most {MAX_ROBOTS} robots (all pairs), not {n}")
        if scn.runtime.mode == "realtime":
            raise ScenarioError(f"{scn.name}: zflock sim models [faults] in lockstep (delays in ticks); this scenario is realtime")
        f = scn.faults or faults.Faults()
        self.p = scn.params
        self.n = n
        self.dt = scn.timing.dt
        self.lv = lv = faults.levels(f, "lockstep")
        ids = np.arange(n)
        self.on = np.array([[i != j and faults.applies(f, i, j) for j in ids] for i in ids], dtype=bool)  # (N, N) faulted links
        self.off_diag = ~np.eye(n, dtype=bool)
        self.keys = {k: np.array([[faults.prefix(scn.seed, k, i, j) for j in ids] for i in ids], dtype=np.uint64) for k in faults.KINDS}
        self.cuts = [(np.isin(ids, sorted(g)), lo, hi) for g, lo, hi in faults.cuts_of(f)]
        self.bad = np.zeros((n, n), dtype=bool)  # the burst chain at tick chain_t
        self.chain_t = -1
        # Messages on the air: slot t % W holds tick t's states until delivered.
        self.w = w = lv.delay + lv.jitter + lv.hold + 2
        self.alive = np.zeros((w, n, n), dtype=bool)
        self.due = np.zeros((w, n, n), dtype=np.int64)
        self.held = np.zeros((w, n, n), dtype=bool)
        self.tick_of = np.full(w, -1, dtype=np.int64)
        self.used = np.full((n, n), -1, dtype=np.int64)  # the newest tick a command used, per pair
        ctl = scn.controller
        self.ttl_ns = round(ctl.ttl * 1e9) if ctl.kind == "robust" else None
        self.memory = np.full((n, n), -1, dtype=np.int64)  # robust: the newest taken tick per pair
        # The states of the last ticks the inboxes or memories can still hand a brain.
        keep = w + (int(ctl.ttl / self.dt) + 2 if self.ttl_ns is not None else 0)
        self.h = keep
        self.hist = np.zeros((keep, 5, n))
        self.edges = np.zeros((n, n), dtype=bool)
        self.started = np.zeros(n, dtype=bool)

    # -- the radio: offer tick t's states, deliver what is due by `now`
    def _offer(self, t: int) -> None:
        lv, n = self.lv, self.n
        on = self.on
        lost = np.zeros((n, n), dtype=bool)
        if lv.loss:
            lost |= faults.units(self.keys["loss"], t) < lv.loss
        if lv.burst:
            start = t - t % faults.BLOCK  # as Link.bad_at: a stationary draw at the block's start, then a step per tick
            if self.chain_t < start:
                self.bad = faults.units(self.keys["burst_init"], start) < lv.bad_share
                self.chain_t = start
            while self.chain_t < t:
                r = faults.units(self.keys["burst_step"], self.chain_t)
                self.bad = np.where(self.bad, r >= lv.p_bad_good, r < lv.p_good_bad)
                self.chain_t += 1
            p = np.where(self.bad, lv.loss_bad, lv.loss_good)
            lost |= (p > 0) & (faults.units(self.keys["burst_loss"], t) < p)
        lost &= on
        t_ns = tick_time_ns(t, self.dt)
        for group, lo, hi in self.cuts:
            if lo <= t_ns < hi:
                lost |= group[:, None] != group[None, :]
        d = np.full((n, n), lv.delay, dtype=np.int64)
        if lv.jitter:
            d += faults.jitter_of(faults.units(self.keys["delay"], t), lv.jitter)
        s = t % self.w
        self.alive[s] = self.off_diag & ~lost
        self.due[s] = t + np.where(on, d, 0)
        self.held[s] = on & (faults.units(self.keys["reorder"], t) < lv.reorder) if lv.reorder else False
        self.tick_of[s] = t

    def _deliver(self, now: int) -> np.ndarray:
        """The newest tick delivered by ``now`` per pair (-1: none), as ``Link.due(now)`` releases them."""
        ticks = self.tick_of[:, None, None]
        on_time = self.alive & ~self.held & (self.due == now)
        overtaking = np.where(on_time, ticks, -1).max(axis=0)  # a held state goes right behind a later one
        released = self.alive & self.held & (self.due <= now) & ((self.due + self.lv.hold <= now) | (ticks < overtaking))
        out = on_time | released
        self.alive &= ~out
        return np.where(out, ticks, -1).max(axis=0)

    def _t_ns(self, ticks: np.ndarray) -> np.ndarray:
        """``tick_time_ns`` of an array of ticks, to the nanosecond (the same products, rounded half to even)."""
        return np.round(ticks * self.dt * 1e9).astype(np.int64)

    # -- one command
    def step(self, k: int, t_ns: int, state: State) -> tuple[Taken, np.ndarray, np.ndarray, bool]:
        """Tick k: what each brain is handed, its edges (src, dst sorted by (src, dst)) and whether an edge went."""
        hist = self.hist
        hist[k % self.h] = (state.x, state.y, state.theta, state.v, state.w)
        if k == 0:  # the tick-0 states, exchanged before the first command (no take, nothing used)
            taken = np.where(self.off_diag, 0, -1)
        else:
            if k >= 2:
                self._offer(k - 1)
                taken = self._deliver(k - 1)
            else:  # tick 0's states: the handshake, all delivered
                taken = np.where(self.off_diag, 0, -1)
            taken = np.where(taken > self.used, taken, -1)
            self.used = np.maximum(self.used, taken)
        if self.ttl_ns is None:
            src_tick = taken
        else:
            self.memory = np.maximum(self.memory, taken)
            self.memory[(self.memory >= 0) & (t_ns - self._t_ns(self.memory) > self.ttl_ns)] = -1
            src_tick = self.memory
        i, j = np.nonzero(src_tick >= 0)  # row-major: sorted by (receiver, sender), as Brain sorts by id
        s = src_tick[i, j]
        rows = hist[s % self.h]  # (E0, 5, N)
        e0 = np.arange(i.size)
        x, y, th, v, w = (rows[e0, c, j] for c in range(5))
        if self.ttl_ns is not None:
            x, y, th = robust.propagate(x, y, th, v, w, (t_ns - self._t_ns(s)) * 1e-9)
        r = np.hypot(state.x.take(i) - x, state.y.take(i) - y)
        was = self.edges[i, j]
        present = control.hysteresis_edges(was, r, ~self.started.take(i), self.p)
        self.started[i[r < self.p.R]] = True
        new = np.zeros_like(self.edges)
        new[i[present], j[present]] = True
        removed = bool(np.any(self.edges & ~new))
        self.edges = new
        keep = present.nonzero()[0]
        used = Taken(i.take(keep), j.take(keep), x.take(keep), y.take(keep), th.take(keep), v.take(keep))
        return used, used.i, used.j, removed
