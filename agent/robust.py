"""The robust controller: four small mechanisms beside the paper's plain law, for a radio that
loses, delays and reorders states (issue 13, item 3). Pure numpy/Python: no I/O, no clock, the
caller passes the times in (``t_ns`` of simulated time, as on the wire).

The plain law (``control.commands`` via ``Brain.decide``) takes one state per neighbour as if it
were q_j(t) now (ARCHITECTURE.md, "Information model", step 3). Each mechanism below changes one
piece of that, and says why:

1. **Neighbour memory with a TTL** (changes *which* states reach the law). Plain: a neighbour
   whose state was lost this tick is absent, so its edge is dropped and rule 3 re-adds it only
   at r < R - eps2. Robust: the newest state of each neighbour (by its ``t_ns``) is kept until
   it is more than ``ttl`` of simulated time old, so a neighbour silent for a few ticks still
   enters the laws. An older state arriving late (delay, reordering) never replaces a newer one.
   The TTL must exceed the oldest a state can arrive (delay + jitter + one tick): below that every
   state expires unused and the robot runs with no neighbour at all, worse than the plain law
   (in-process lockstep, 500 ms delay, ttl 0.5 s: d_min 0.42 < r0; ttl 1 s: 2.35).
2. **Extrapolation** (changes *where* the law believes the neighbour is). Plain: a state of
   t_j is used as q_j(t). Robust: it is propagated to the time of use t with the unicycle model
   (q' = v e(theta), theta' = w) at its own constant v, w: the exact arc (``propagate``), which
   is the straight line at w = 0; v, w are left as they were. The gradient term of the speed
   law and the heading consensus then use the neighbour's best estimate now, not t - t_j ago.
3. **Edge-rule tolerance** (changes the hysteresis rule's *input*, not the rule). A silent
   neighbour within the TTL is still handed to ``control.hysteresis_edges`` with its
   extrapolated distance and the brain's ``was`` set: it stays an edge under rule 4 while that
   distance is < R, and goes at once if it reaches R (its extrapolated motion says it left) or
   when its state expires. So an edge at R - eps2 <= r < R is no longer lost for good to one
   missing tick. No new rule: the paper's rules 1-4 apply to the remembered neighbourhood.
4. **Commands within the analytic bounds** (changes the law's *output*, as a last guard). The
   laws are bounded for headings within [-pi, pi] (Remarks after Thms 3.1/3.2); headings here
   are continuous, extrapolated headings add w dt, and a state may carry anything the Intake
   lets through. u and tau are clipped to the theorem's bounds for this flock, computed once
   from the scenario (``command_bounds``): |u| <= (N - 1 + n_obstacles)(max|phi| + M1) and
   |tau| <= |theta_r''| + M2 + 2 pi k_theta, the bounds ``zflock analyze`` reports (world.goals).
   theta_r'' is 0 for the flock's linear reference; while sensing, it is the mean obstacle
   feed-forward the law used, itself capped once from the arena's kinematics (``feedforward_cap``).
   A non-finite command becomes 0, as the world's ``apply_limits`` would apply it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import msgspec
import numpy as np

from zflock import protocol
from zflock.agent import bounds
from zflock.config import Scenario

# --------------------------------------------------------------------------- 2. extrapolation


def propagate(x: np.ndarray, y: np.ndarray, theta: np.ndarray, v: np.ndarray, w: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unicycle at constant v, w over dt (any sign) [s]: (x, y, theta) after dt; all shapes broadcast.

    Exact arc: x + v/w (sin(theta + w dt) - sin theta), y - v/w (cos(theta + w dt) - cos theta),
    written as the chord v dt sinc(h) along the mid heading theta + h, h = w dt / 2: the same
    numbers without the v/w cancellation as w -> 0, and exactly the straight line
    x + v dt cos(theta) at w = 0 (sinc(0) = 1 is taken, not computed). Heading: theta + w dt.
    """
    x, y, theta, v, w, dt = (np.asarray(a, dtype=float) for a in (x, y, theta, v, w, dt))
    h = 0.5 * w * dt
    one = np.empty(h.shape)  # (np.ones' numbers without its Python wrapper; h is an array or a numpy scalar)
    one.fill(1.0)
    sinc = np.divide(np.sin(h), h, out=one, where=h != 0.0)
    chord = v * dt * sinc
    mid = theta + h
    return x + chord * np.cos(mid), y + chord * np.sin(mid), theta + w * dt


# --------------------------------------------------------------------------- 4. bounds and clamp


class CommandBounds(NamedTuple):
    """The theorem's command bounds for one flock, computed once (``command_bounds``)."""

    u: float  # (N - 1 + n_obstacles)(max|phi| + M1)
    tau: float  # M2 + 2 pi k_theta: the heading bound without its theta_r'' term
    feedforward: float  # the largest |theta_r''| an obstacle feed-forward may add to ``tau``


class Clamped(NamedTuple):
    u: float
    tau: float
    clamped: bool  # a command was cut (or was not finite)


def feedforward_cap(scn: Scenario, u_bound: float) -> float:
    """A bound on a projection agent's heading acceleration |theta_hat''| for this scenario; 0 without obstacles.

    theta_hat'' = (d x d'')/|d|^2 - 2 (d x d')(d . d')/|d|^4 (control.project_on_circle), so
    |theta_hat''| <= (|u| + |v w|)/|d| + |v|^2/|d|^2 with |d| > the obstacle's radius, |v|, |w|
    within the arena's limits and |u| within the speed bound and the actuator limit.
    """
    if not scn.obstacles:
        return 0.0
    r = min(o.radius for o in scn.obstacles)
    ar = scn.arena
    u = min(u_bound, scn.limits.u_max)
    return (u + ar.v_max * ar.w_max) / r + ar.v_max**2 / r**2


def command_bounds(scn: Scenario) -> CommandBounds:
    """The bounds of ``world.goals`` (bound_u, bound_tau) for ``scn``'s N robots and obstacles."""
    p = scn.params
    u = float(bounds.speed_bound(max(scn.robots - 1, 0), len(scn.obstacles), p))
    tau = float(bounds.heading_bound(0.0, 2 * math.pi, p))
    return CommandBounds(u, tau, feedforward_cap(scn, u))


def feedforward(agents: Sequence[protocol.ProjectionAgent]) -> float:
    """The theta_r'' the heading law used: the mean theta_ddot of the sensed agents, 0 without (control.commands)."""
    return sum(g.theta_ddot for g in agents) / len(agents) if agents else 0.0


def clamp(u: float, tau: float, b: CommandBounds, theta_r_ddot: float = 0.0) -> Clamped:
    """u within +-b.u, tau within +-(b.tau + min(|theta_r''|, b.feedforward)); in-bound values unchanged."""
    ff = abs(theta_r_ddot)
    tau_lim = b.tau + (min(ff, b.feedforward) if math.isfinite(ff) else b.feedforward)
    out = []
    cut = False
    for c, lim in ((u, b.u), (tau, tau_lim)):
        if not math.isfinite(c):
            out.append(0.0)
            cut = True
        elif abs(c) > lim:
            out.append(math.copysign(lim, c))
            cut = True
        else:
            out.append(c)
    return Clamped(out[0], out[1], cut)


# --------------------------------------------------------------------------- 1. memory (and 3.)


class RobustMemory:
    """The newest state of each neighbour and its time, kept ``ttl_s`` of simulated time (mechanism 1).

    ``update(states, now_ns)`` then ``neighbours_at(now_ns)`` gives the states to hand
    ``Brain.decide`` (mechanisms 2 and 3), ``clamp`` its output (mechanism 4). A state is used
    while |now - t_ns| <= ttl: exactly ttl old is still used, older is forgotten; a state from
    further ahead than ttl (a clock that disagrees) is not taken in.
    """

    def __init__(self, ttl_s: float, command_bounds: CommandBounds) -> None:
        if not (ttl_s > 0 and math.isfinite(ttl_s)):
            raise ValueError(f"ttl_s must be positive and finite, not {ttl_s!r}")
        self.ttl_ns = round(ttl_s * 1e9)
        self.bounds = command_bounds
        self.held: dict[int, protocol.RobotState] = {}  # id -> newest state (bounded by the robot ids)

    @classmethod
    def for_scenario(cls, scn: Scenario, ttl_s: float) -> RobustMemory:
        return cls(ttl_s, command_bounds(scn))

    def __len__(self) -> int:
        return len(self.held)

    def clear(self) -> None:
        """Forget every neighbour (with ``Brain.reset``: a restarted robot or clock)."""
        self.held.clear()

    def update(self, states: Iterable[protocol.RobotState], now_ns: int) -> None:
        """Take in ``states`` (any order, duplicates, late ones) at ``now_ns``; forget those older than the TTL."""
        for s in states:
            if s.t_ns - now_ns > self.ttl_ns:
                continue
            old = self.held.get(s.id)
            # Strictly newer only: a late or reordered state never replaces a newer one, and of two
            # of one time the first stays (the law's input must not depend on who came last).
            if old is None or s.t_ns > old.t_ns:
                self.held[s.id] = s
        for j in [j for j, s in self.held.items() if now_ns - s.t_ns > self.ttl_ns]:
            del self.held[j]

    def neighbours_at(self, now_ns: int) -> list[protocol.RobotState]:
        """Every state within the TTL of ``now_ns``, ascending ids, propagated to ``now_ns``.

        An extrapolated state has x, y, theta at ``now_ns`` and ``t_ns = now_ns``; v, w, ``tick``
        and ``sent_ns`` stay the source's, so ``Decision.neighbour_ticks`` still says how old
        the information was. A state of ``now_ns`` itself is returned as it is (the same object).
        """
        held, ttl = self.held, self.ttl_ns
        used = [s for s in (held[j] for j in sorted(held)) if abs(now_ns - s.t_ns) <= ttl]
        moving = [s for s in used if s.t_ns != now_ns]
        if not moving:
            return used
        # Rows of one quantity, contiguous: numpy's sin/cos then take the loop world.sim's (N,) arrays take.
        a = np.array([(s.x, s.y, s.theta, s.v, s.w, (now_ns - s.t_ns) * 1e-9) for s in moving], dtype=float).T.copy()
        x, y, th = (c.tolist() for c in propagate(a[0], a[1], a[2], a[3], a[4], a[5]))
        replace = msgspec.structs.replace
        moved = [replace(s, x=x[i], y=y[i], theta=th[i], t_ns=now_ns) for i, s in enumerate(moving)]
        if len(moved) == len(used):  # lockstep: every state is of the tick before
            return moved
        new = {s.id: m for s, m in zip(moving, moved)}
        return [new.get(s.id, s) for s in used]

    def clamp(self, u: float, tau: float, theta_r_ddot: float = 0.0) -> Clamped:
        """``clamp`` with this flock's bounds."""
        return clamp(u, tau, self.bounds, theta_r_ddot)
