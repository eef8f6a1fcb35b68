"""The flocking goals of a run, computed the same way from memory (``zflock sim``) or from a
recording (``zflock analyze``): a streaming tracker fed one tick at a time.

Definitions (the keys of ``--json``):

- ``t_heading_s``: time after which every |wrap(theta_i - theta_r(t))| stays < 0.01 rad; 0 if
  always, null if still violated at the last tick.
- ``t_speed_s``: time after which max v - min v stays < 0.01; same conventions.
- ``d_min``: minimum pairwise distance over the run (goal: > r0).
- ``connected``: G(0) of the paper's rule 1 is connected and so is every tick's graph from tick 1
  on (tick 0's command graph is G(0) itself, the t = 0 states being exchanged before the first
  command, ARCHITECTURE.md; recordings made before that have an empty one). Edges are the
  commands' directed N_i, taken undirected.
- ``max_abs_u``/``max_abs_tau``: largest computed command (before actuator limits).
- ``bound_u = (N - 1 + n_obstacles)(max|phi| + M1)`` and ``bound_tau = max|theta_r''| + M2 +
  2 pi k_theta`` (the paper's premise: headings and theta_r in [-pi, pi]; theta_r'' includes the
  obstacle feed-forward seen in the run).
- ``obstacle_clearance``: minimum robot-to-obstacle-surface distance (null without obstacles).
"""

from __future__ import annotations

import math

import msgspec
import numpy as np

from zflock.agent import bounds, control
from zflock.config import Scenario
from zflock.layouts import State
from zflock.world.neighbours import connected as graph_connected
from zflock.world.neighbours import min_distance, pairs_within
from zflock.world.tick import initial_graph

HEADING_TOL_RAD = 0.01
TOO_CLOSE_LISTED = 10
SPEED_TOL = 0.01


class Precondition(msgspec.Struct, kw_only=True):
    """The theorem's start conditions: no pair closer than r0, G(0) connected and V1(0) < U_M
    (paper's V1max form too). ``too_close``: the pairs (i, j, distance) closer than r0, closest
    first (at most TOO_CLOSE_LISTED); a start with any is refused unless forced."""

    connected: bool
    edges: int
    v1_0: float
    v1max: float
    U_M: float
    ok: bool
    warnings: list[str] = []
    too_close: list[tuple[int, int, float]] = []


class Goals(msgspec.Struct, kw_only=True):
    t_heading_s: float | None
    t_speed_s: float | None
    d_min: float
    connected: bool
    max_abs_u: float
    max_abs_tau: float
    bound_u: float
    bound_tau: float
    obstacle_clearance: float | None
    robots: int
    ticks: int
    precondition_ok: bool
    v1_0: float
    v1max: float
    collisions: int  # ticks with some pair closer than r0
    obstacle_contacts: int  # ticks with some robot inside an obstacle
    clips_u: int
    clips_tau: int
    duration_s: float
    # Connectivity tick by tick (``connected`` is "at every tick"): ticks from tick 1 on at which the
    # graph was split, and the time of the last one (None: never), so a flock that split (a
    # partition) and came back together says when.
    split_ticks: int = 0
    last_split_s: float | None = None


def check_precondition(scn: Scenario, state0: State) -> Precondition:
    p = scn.params
    n = state0.x.shape[0]
    i, j, r = initial_graph(scn, state0)
    conn = graph_connected(n, i, j)
    # V1 = 1/2 sum_i sum_{j in N_i} U: each undirected edge appears twice in the double sum.
    v1_0 = bounds.lyapunov_v1(np.concatenate([r, r]), state0.v, p)
    v1max = bounds.v1_max(state0.v, p)
    warnings = []
    close, n_close = _too_close(state0, p.r0)
    if close:
        a, b, d = close[0]
        more = f" (and {n_close - 1} more pairs)" if n_close > 1 else ""
        warnings.append(
            f"robots {a} and {b} start {d:.3g} m apart, closer than r0 = {p.r0:g}{more}: outside the theorem "
            "(V1 is not defined there; collision avoidance is not guaranteed)"
        )
    if not conn:
        warnings.append("G(0) is not connected: the theorem's cohesion guarantee does not apply")
    if not v1_0 < p.U_M:
        warnings.append(
            f"V1(0) = {v1_0:.3f} >= U_M = {p.U_M}: outside the basin where collision avoidance and "
            "connectivity are guaranteed"
        )
    u_edge = float(control.coordination(np.array([p.R - p.eps2]), p)[0])
    if u_edge > 0:  # only then is the paper's V1max form stricter than V1(0) < U_M
        if not v1max < p.U_M:
            warnings.append(f"paper's V1max = {v1max:.3f} >= U_M = {p.U_M}")
        if v1_0 > v1max - (n - 1) * (n - 2) / 2 * u_edge:
            warnings.append("V1(0) exceeds V1max - (N-1)(N-2)/2 U(R0 - eps2) (paper, eq. V10)")
    return Precondition(
        connected=conn, edges=int(i.size), v1_0=v1_0, v1max=v1max, U_M=p.U_M, ok=not warnings, warnings=warnings,
        too_close=close,
    )


def start_refusal(pre: Precondition) -> str:
    """Why a start must not run unless forced ("" if it may): a pair closer than r0."""
    if not pre.too_close:
        return ""
    return next(w for w in pre.warnings if w.startswith("robots ")) + "; refused (--force runs it anyway)"


def _too_close(state0: State, r0: float) -> tuple[list[tuple[int, int, float]], int]:
    """Pairs closer than r0 at the start, closest first (at most TOO_CLOSE_LISTED), and how many there are."""
    i, j, r = pairs_within(state0.q, r0)
    order = np.argsort(r, kind="stable")[:TOO_CLOSE_LISTED]
    return [(int(i[k]), int(j[k]), float(r[k])) for k in order], int(r.size)


class GoalTracker:
    """Feed ``update`` once per tick, in tick order; ``result`` gives the Goals."""

    def __init__(self, scn: Scenario, precondition: Precondition) -> None:
        self.scn = scn
        self.p = scn.params
        self.pre = precondition
        self.ticks = 0
        self.last_t_s = 0.0
        self.dt = scn.timing.dt
        self.heading_bad_until: float | None = 0.0  # time of the first tick after the last violation
        self.speed_bad_until: float | None = 0.0
        self.heading_ok_now = True
        self.speed_ok_now = True
        self.d_min = math.inf
        self.clearance = math.inf
        self.graph_ok = precondition.connected
        self.split_now = False  # the graph of the last tick checked was not connected
        self.split_ticks = 0
        self.last_split_t: float | None = None
        self.prev_edges: np.ndarray | None = None  # undirected edge keys of the last tick
        self.graph_seen = False
        self.max_u = 0.0
        self.max_tau = 0.0
        self.max_ref_ddot = 0.0
        self.collisions = 0
        self.contacts = 0
        self.clips_u = 0
        self.clips_tau = 0
        self.obs_c = np.array([[o.x, o.y] for o in scn.obstacles], dtype=float).reshape(-1, 2)
        self.obs_r = np.array([o.radius for o in scn.obstacles], dtype=float)

    def update(
        self,
        tick: int,
        t_ns: int,
        state: State,
        u: np.ndarray,
        tau: np.ndarray,
        src: np.ndarray,
        dst: np.ndarray,
        *,
        beta_theta_ddot: np.ndarray | None = None,
        clipped_u: int = 0,
        clipped_tau: int = 0,
        edges_removed: bool | None = None,
        d_min: float | None = None,
    ) -> None:
        """One tick: true state (N,) fields, computed commands u, tau (N,), directed edges src -> dst (E,).

        ``edges_removed`` may tell whether an edge disappeared since the last tick (adding edges
        cannot disconnect a graph; True when unsure is fine), sparing the tracker its per-tick edge
        bookkeeping and most connectivity checks; None lets the tracker find out itself.
        ``d_min`` may pass this tick's exact minimum pairwise distance if the caller has it.
        """
        n = state.x.shape[0]
        t_s = t_ns * 1e-9
        self.ticks += 1
        self.last_t_s = t_s
        self._convergence(state, t_s, t_s + self.dt)
        self._distances(state, d_min)
        if tick >= 1:
            self._connectivity(n, src, dst, edges_removed, t_s)
        if u.size:
            self.max_u = max(self.max_u, float(np.max(np.abs(u))))
            self.max_tau = max(self.max_tau, float(np.max(np.abs(tau))))
        if beta_theta_ddot is not None and beta_theta_ddot.size:
            self.max_ref_ddot = max(self.max_ref_ddot, float(np.max(np.abs(beta_theta_ddot))))
        self.clips_u += clipped_u
        self.clips_tau += clipped_tau

    def _convergence(self, state: State, t_s: float, next_t: float) -> None:
        """Headings to theta_r(t) and speeds to one value: a violation now moves the times past it."""
        p = self.p
        theta_r = p.theta_r + p.theta_r_rate * t_s
        if _any_heading_off(state.theta - theta_r):
            self.heading_bad_until = next_t
            self.heading_ok_now = False
        else:
            self.heading_ok_now = True
        if state.v.size and float(state.v.max() - state.v.min()) >= SPEED_TOL:
            self.speed_bad_until = next_t
            self.speed_ok_now = False
        else:
            self.speed_ok_now = True

    def _distances(self, state: State, d_min: float | None) -> None:
        """Pairwise minimum (collisions below r0) and clearance to the obstacles' surfaces."""
        p = self.p
        q = state.q
        dm = min_distance(q, p.R) if d_min is None else d_min
        self.d_min = min(self.d_min, dm)
        if dm < p.r0:
            self.collisions += 1
        if self.obs_r.size and q.shape[0]:  # a tick at which no robot counts (all braked) has no clearance
            d = q[:, None, :] - self.obs_c[None, :, :]
            surf = np.hypot(d[..., 0], d[..., 1]) - self.obs_r[None, :]
            c = float(surf.min())
            self.clearance = min(self.clearance, c)
            if c <= 0:
                self.contacts += 1

    def _connectivity(self, n: int, src: np.ndarray, dst: np.ndarray, edges_removed: bool | None, t_s: float) -> None:
        """Connected from tick 1 on: checked in full only when an edge may have gone (adding cannot
        disconnect) or while the graph is split (adding may join it again)."""
        first = not self.graph_seen
        self.graph_seen = True
        if edges_removed is None:
            keys = np.unique(np.minimum(src, dst) * n + np.maximum(src, dst))
            removed = self.prev_edges is None or np.setdiff1d(self.prev_edges, keys, assume_unique=True).size > 0
            self.prev_edges = keys
        else:
            removed = edges_removed
            self.prev_edges = None  # not kept while the caller vouches: a later unhinted tick checks fully
        if removed or first or self.split_now:
            self.split_now = not graph_connected(n, src, dst)
        if self.split_now:
            self.graph_ok = False
            self.split_ticks += 1
            self.last_split_t = t_s

    def result(self) -> Goals:
        p = self.p
        # The run's robot count, not the last tick's: a truncated recording's last tick may hold
        # a few robots' odometry only, and the bound is the whole flock's.
        n = self.scn.robots
        return Goals(
            t_heading_s=None if not self.heading_ok_now else _round_t(self.heading_bad_until),
            t_speed_s=None if not self.speed_ok_now else _round_t(self.speed_bad_until),
            d_min=self.d_min,
            connected=self.graph_ok,
            max_abs_u=self.max_u,
            max_abs_tau=self.max_tau,
            bound_u=float(bounds.speed_bound(max(n - 1, 0), self.obs_r.size, p)),
            bound_tau=float(bounds.heading_bound(self.max_ref_ddot, 2 * math.pi, p)),
            obstacle_clearance=self.clearance if self.obs_r.size else None,
            robots=n,
            ticks=self.ticks,
            precondition_ok=self.pre.ok,
            v1_0=self.pre.v1_0,
            v1max=self.pre.v1max,
            collisions=self.collisions,
            obstacle_contacts=self.contacts,
            clips_u=self.clips_u,
            clips_tau=self.clips_tau,
            duration_s=_round_t(self.last_t_s + self.dt) if self.ticks else 0.0,
            split_ticks=self.split_ticks,
            last_split_s=_round_t(self.last_split_t),
        )


def _any_heading_off(dev: np.ndarray) -> bool:
    """any(|wrap_angle(dev)| >= HEADING_TOL_RAD), deciding with a cheap remainder where it is clear.

    The remainder and wrap_angle agree to ~1e-10 rad for |dev| < 1e6 rad; only headings within
    1e-6 of the tolerance (or huge ones) pay for the exact complex-exponential wrap.
    """
    if dev.size == 0:
        return False
    if float(np.max(np.abs(dev))) > 1e6:
        return bool(np.any(np.abs(bounds.wrap_angle(dev)) >= HEADING_TOL_RAD))
    cheap = np.abs(np.remainder(dev + math.pi, 2.0 * math.pi) - math.pi)
    if np.any(cheap >= HEADING_TOL_RAD + 1e-6):
        return True
    unsure = dev[cheap > HEADING_TOL_RAD - 1e-6]
    return bool(np.any(np.abs(bounds.wrap_angle(unsure)) >= HEADING_TOL_RAD))


def _round_t(t: float | None) -> float | None:
    return None if t is None else round(t, 9)


def goals_table(g: Goals, title: str = "goals") -> str:
    """A human-readable table of the goals with pass/fail marks."""
    rows = [
        ("heading converged (s)", _fmt(g.t_heading_s), g.t_heading_s is not None),
        ("speed converged (s)", _fmt(g.t_speed_s), g.t_speed_s is not None),
        ("min distance", f"{g.d_min:.3f}", g.collisions == 0),
        ("graph connected", str(g.connected) if g.connected else f"False: split at {g.split_ticks} ticks, the last at {_fmt(g.last_split_s)} s", g.connected),
        ("max |u| / bound", f"{g.max_abs_u:.3f} / {g.bound_u:.3f}", g.max_abs_u <= g.bound_u),
        ("max |tau| / bound", f"{g.max_abs_tau:.3f} / {g.bound_tau:.3f}", g.max_abs_tau <= g.bound_tau),
    ]
    if g.obstacle_clearance is not None:
        rows.append(("obstacle clearance", f"{g.obstacle_clearance:.3f}", g.obstacle_contacts == 0))
    rows.append(("precondition V1(0) < U_M", f"{g.precondition_ok} (V1(0) = {g.v1_0:.3f})", g.precondition_ok))
    width = max(len(r[0]) for r in rows)
    lines = [f"{title}: {g.robots} robots, {g.ticks} ticks, {g.duration_s:g} s"]
    for name, value, ok in rows:
        lines.append(f"  {'ok  ' if ok else 'FAIL'} {name:<{width}}  {value}")
    return "\n".join(lines)


def _fmt(t: float | None) -> str:
    return "never" if t is None else f"{t:.2f}"
