"""The paper's bounded flocking laws as pure numpy functions: the robot's brain.

No I/O, no clock, no globals. Every function works on *edge lists* so that the same code runs
inside one robot process (M = 1 robot, its E received neighbours) and in the vectorised
simulator (M = N robots, all E directed edges at once): an edge e belongs to robot ``owner[e]``
and carries the neighbour's state. Shapes are in the comments: (M,) per robot, (E,) per edge,
(B,) per obstacle projection agent.

Headings are continuous reals and are never wrapped here (READINGS: wrapping makes tau jump at
+-pi); wrap only for display and metrics (``bounds.wrap_angle``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from zflock.config import LawParams

# I0 = integral of exp(-x^2 / (1 - x^2)) over (-1, 1), the bump's area (READINGS: ~1.20690), by
# 200-point Gauss-Legendre (the integrand is C-infinity with all derivatives vanishing at +-1).
# A literal, the quadrature's value to the last bit (tests/test_control.py recomputes it): the rule
# is an eigenproblem that cost every robot process ~0.1 s at import, and robots need only I0.
I0 = 1.206900322437883


@functools.cache
def gauss_legendre() -> tuple[np.ndarray, np.ndarray]:
    """The 200-point Gauss-Legendre nodes and weights on [-1, 1], (200,) each, read-only; computed on first use."""
    x, w = np.polynomial.legendre.leggauss(200)
    x.setflags(write=False)
    w.setflags(write=False)
    return x, w


# --------------------------------------------------------------------------- saturations


def saturate(s: np.ndarray, L: float, M: float) -> np.ndarray:
    """Linear saturation sigma_k (paper, PROBLEM FORMULATION, i-iii).

    Odd, nondecreasing, the identity on [-L, L], |sigma| <= M. For L < M the tail is
    L + (M - L) tanh((|s| - L) / (M - L)): continuous, C^1 at L, strictly below M. L = M is the
    plain clip (the READINGS default).
    """
    s = np.asarray(s, dtype=float)
    if L >= M:
        # maximum/minimum: the numbers of np.clip, without its Python-level wrapper, which costs
        # more than the arithmetic on a robot's few-element arrays.
        return np.minimum(np.maximum(s, -M), M)
    mag = np.abs(s)
    tail = L + (M - L) * np.tanh((mag - L) / (M - L))
    return np.where(mag <= L, s, np.sign(s) * tail)


# --------------------------------------------------------------------------- coordination function


class Bump(NamedTuple):
    """Derived constants of phi: p1 < 0 on (r0, a), p2 > 0 on (A, R0); centres s0, s1; half widths h1, h2."""

    p1: float
    p2: float
    s0: float
    s1: float
    h1: float
    h2: float


def bump(p: LawParams) -> Bump:
    """p1 = -U_M/(h1 I0), p2 = +U_M/(h2 I0) so U falls from U_M to 0 on (r0, a) and rises back on (A, R0) (READINGS)."""
    return _bump_of(p)[0]


@functools.lru_cache(maxsize=64)
def _bump_of(p: LawParams) -> tuple[Bump, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``bump(p)``, once per LawParams (frozen, so hashable), with phi's constants per side of the
    split (a + A)/2 as arrays for ``_phi_live``: split (1,), then centre, half width, peak (2,) each,
    [0] the repulsive bump (r < split), [1] the attractive one (Python floats cost a conversion per call)."""
    h1 = (p.a - p.r0) / 2.0
    h2 = (p.R0 - p.A) / 2.0
    b = Bump(-p.U_M / (h1 * I0), p.U_M / (h2 * I0), (p.r0 + p.a) / 2.0, (p.R0 + p.A) / 2.0, h1, h2)
    return b, *(_read_only(np.array(c)) for c in ((0.5 * (p.a + p.A),), (b.s0, b.s1), (b.h1, b.h2), (b.p1, b.p2)))


def _bump_kernel(x: np.ndarray) -> np.ndarray:
    """exp(-x^2/(1-x^2)) on |x| < 1, 0 elsewhere. x: any shape."""
    x = np.asarray(x)
    inside = np.abs(x) < 1.0
    out = np.zeros(x.shape)
    # Only the (usually few) points inside the bump pay for the exp: most edges sit in the dead zone.
    if inside.any():
        xs = x[inside]
        out[inside] = np.exp(-(xs**2) / (1.0 - xs**2))
    return out


def _bump_integral(x: np.ndarray) -> np.ndarray:
    """F(x) = integral of the kernel from -1 to clip(x, -1, 1). x: (K,) -> (K,)."""
    x = np.clip(np.asarray(x, dtype=float), -1.0, 1.0)
    half = (x + 1.0) / 2.0  # (K,)
    gl_x, gl_w = gauss_legendre()
    nodes = half[..., None] * (gl_x + 1.0) - 1.0  # (K, 200) nodes mapped onto [-1, x]
    partial = half * np.sum(gl_w * _bump_kernel(nodes), axis=-1)
    return np.where(x >= 1.0, I0, partial)  # the full integral is I0 exactly, not a re-rounded copy


def phi(r: np.ndarray, p: LawParams, *, repulsive_only: bool = False) -> np.ndarray:
    """phi(s) = dU/ds, the bump function of the paper's SIMULATION section. r: (E,) -> (E,).

    Zero below r0, on the dead zone [a, A] and beyond R0. ``repulsive_only`` keeps only the
    (r0, a) branch: obstacle agents never attract (READINGS, Obstacles).
    """
    r = np.asarray(r, dtype=float)
    live, ph = _phi_live(r.reshape(-1), p, repulsive_only)
    out = np.zeros(r.size)
    out[live] = ph
    return out.reshape(r.shape)


def _phi_live(r: np.ndarray, p: LawParams, repulsive_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(live, phi(r)[live]): the indices of r (E,) inside a bump's open support, ascending, and phi
    there; phi is exactly 0 at every other index. Few numpy calls: a robot has a few edges."""
    b, split, centre, half, peak = _bump_of(p)
    if repulsive_only:
        x = (r - b.s0) / b.h1
    else:  # the supports are disjoint: one kernel, on the bump r can be in (np.where(r < split, ...)'s numbers)
        side = split.searchsorted(r, "right")  # 0 exactly where r < split (NaN: 1)
        x = (r - centre[side]) / half[side]
    live = (np.abs(x) < 1.0).nonzero()[0]
    if not live.size:
        return live, x[live]
    sq = x[live] ** 2
    # _bump_kernel's exp(-x^2 / (1 - x^2)): x^2 / (x^2 - 1) is the same number, one call fewer
    return live, (b.p1 if repulsive_only else peak[side[live]]) * np.exp(sq / (sq - 1.0))


def phi_max(p: LawParams) -> float:
    """max |phi| (the bump peaks at its centre): the gradient bound used in the speed-law bound."""
    b = bump(p)
    return max(abs(b.p1), abs(b.p2))


def coordination(r: np.ndarray, p: LawParams) -> np.ndarray:
    """U(r) = U_M + integral_0^r phi (READINGS; properties P1-P4, dead zone [a, A]). r: (E,) -> (E,)."""
    b = bump(p)
    r = np.asarray(r, dtype=float)
    flat = r.reshape(-1)
    # p1 h1 = -U_M/I0 and p2 h2 = U_M/I0; written as fractions of I0 so that the dead zone is
    # exactly 0 (the full quadrature reproduces I0 to the bit).
    fallen = _bump_integral((flat - b.s0) / b.h1) / I0  # 0 .. 1 across (r0, a)
    risen = _bump_integral((flat - b.s1) / b.h2) / I0  # 0 .. 1 across (A, R0)
    return (p.U_M * ((1.0 - fallen) + risen)).reshape(r.shape)


def coordination_gradient(q_i: np.ndarray, q_j: np.ndarray, p: LawParams, *, repulsive_only: bool = False) -> np.ndarray:
    """grad_{q_i} U(||q_i - q_j||) = phi(r) (q_i - q_j)/r; zero at r = 0. q_i, q_j: (E, 2) -> (E, 2)."""
    d = q_i - q_j  # (E, 2)
    r = np.hypot(d[:, 0], d[:, 1])  # (E,)
    scale = np.divide(phi(r, p, repulsive_only=repulsive_only), r, out=np.zeros_like(r), where=r > 0)
    return d * scale[:, None]


# Distances are needed exactly (as np.hypot gives them) only near the places below; elsewhere any
# value within this relative error gives the same commands and the same graph.
DISTANCE_REL_TOL = 1e-9


def _within_tol(r: np.ndarray, spans: tuple[tuple[float, float], ...]) -> np.ndarray:
    """r (E,) >= 0 -> (E,) bool: r is within DISTANCE_REL_TOL of one of the closed spans [a, b]."""
    tol = DISTANCE_REL_TOL
    r = np.asarray(r, dtype=float)
    out = np.zeros(r.shape, dtype=bool)
    for a, b in spans:
        out |= (r >= a / (1.0 + tol)) & (r <= b / (1.0 - tol))
    return out


def phi_support(r: np.ndarray, p: LawParams) -> np.ndarray:
    """Where phi(r) can be non-zero ([r0, a] and [A, R0], widened by DISTANCE_REL_TOL). r (E,) -> (E,) bool.

    Elsewhere phi is exactly 0 for r and for anything within the tolerance of it, so the laws
    give the same commands from a cheaper norm there (the simulator uses sqrt(dx^2 + dy^2)).
    """
    return _within_tol(r, ((p.r0, p.a), (p.A, p.R0)))


def near_edge_thresholds(r: np.ndarray, p: LawParams) -> np.ndarray:
    """Where r is within DISTANCE_REL_TOL of a threshold of the edge rule (eps1, R - eps2, R). r (E,) -> (E,) bool.

    Elsewhere ``hysteresis_edges`` decides the same for r and for anything within the tolerance.
    """
    return _within_tol(r, tuple((t, t) for t in (p.eps1, p.R - p.eps2, p.R)))


# --------------------------------------------------------------------------- neighbour graph


def hysteresis_edges(was_edge: np.ndarray, r: np.ndarray, initial: np.ndarray, p: LawParams) -> np.ndarray:
    """The neighbour graph's edge rule (paper, PROBLEM FORMULATION, rules 1-4; R = R0).

    was_edge: (E,) bool; initial: (E,) bool, or one bool for every edge; r: (E,) -> (E,) bool.
    Rule 1 (``initial``): an edge iff eps1 < r < R - eps2. Later, rule 3: an absent edge is added
    when r < R - eps2; rule 4: a present edge is kept while r < R; rule 2 (its "(0)" read as
    "(t)", READINGS): removed once r >= R.
    """
    R = p.R
    later = (r < R - p.eps2) | (was_edge & (r < R))
    if not np.count_nonzero(initial):  # the common case once every robot's graph has started (a bool or (E,))
        return later
    rule1 = (r > p.eps1) & (r < R - p.eps2)
    return np.where(initial, rule1, later)


# --------------------------------------------------------------------------- obstacle projection agents


class ProjectionAgents(NamedTuple):
    """The beta-agents of (robot, obstacle) pairs. All (B,) except q and velocity (B, 2)."""

    q: np.ndarray  # projection point on the circle
    velocity: np.ndarray  # mu P v e(theta)
    v: np.ndarray  # signed speed v r |sin alpha| / ||q_i - O||
    theta: np.ndarray  # heading theta_i + alpha -+ pi/2 (continuous, near theta_i)
    theta_dot: np.ndarray
    theta_ddot: np.ndarray
    distance: np.ndarray  # ||q_i - q_hat||: robot to obstacle surface


def project_on_circle(
    q: np.ndarray, theta: np.ndarray, v: np.ndarray, w: np.ndarray, u: np.ndarray, centre: np.ndarray, radius: np.ndarray
) -> ProjectionAgents:
    """Projection agent of a robot onto a circular obstacle (paper, Avoidance of Obstacles).

    q (B, 2), theta/v/w/u (B,): the robot of each pair; centre (B, 2), radius (B,): its obstacle.
    Position mu q + (1 - mu) O with mu = r/||q - O|| (the paper's "O_r" is O_k); velocity
    mu P v e(theta), P = I - a a^T, a = (q - O)/||q - O|| (Olfati-Saber's beta-agent; the paper's
    speed denominator ||q_r - q_jobs|| is a typo, READINGS).

    The heading theta_hat = theta + alpha -+ pi/2 equals the bearing to O -+ pi/2, so its rates are
    the bearing's: beta' = (d x d')/|d|^2 and beta'' = (d x d'')/|d|^2 - 2 (d x d')(d . d')/|d|^4
    with d = O - q, d' = -v e(theta), d'' = -(u e(theta) + v w e_perp(theta)). ``u`` is the speed
    command in force (a zero-order hold, so the one applied over the last step): our choice,
    since the new command depends on theta_hat'' itself.
    """
    d = centre - q  # (B, 2)
    dist_c = np.hypot(d[:, 0], d[:, 1])  # (B,) robot to centre, > radius outside the obstacle
    mu = radius / dist_c
    q_hat = mu[:, None] * q + (1.0 - mu)[:, None] * centre
    c, s = np.cos(theta), np.sin(theta)
    bearing = np.arctan2(d[:, 1], d[:, 0])
    alpha = np.angle(np.exp(1j * (bearing - theta)))  # wrapped to (-pi, pi]: a relative angle
    v_hat = v * radius * np.abs(np.sin(alpha)) / dist_c
    theta_hat = theta + alpha + np.where(alpha > 0, -np.pi / 2, np.pi / 2)
    a_unit = -d / dist_c[:, None]
    e = np.stack([c, s], axis=1)
    e_perp_a = e - np.sum(e * a_unit, axis=1)[:, None] * a_unit  # P e(theta)
    velocity = (mu * v)[:, None] * e_perp_a
    dd = -v[:, None] * e  # d'
    ddd = -(u[:, None] * e + (v * w)[:, None] * np.stack([-s, c], axis=1))  # d''
    d2 = dist_c**2
    cross1 = d[:, 0] * dd[:, 1] - d[:, 1] * dd[:, 0]
    cross2 = d[:, 0] * ddd[:, 1] - d[:, 1] * ddd[:, 0]
    dot1 = np.sum(d * dd, axis=1)
    theta_dot = cross1 / d2
    theta_ddot = cross2 / d2 - 2.0 * cross1 * dot1 / d2**2
    return ProjectionAgents(q_hat, velocity, v_hat, theta_hat, theta_dot, theta_ddot, dist_c - radius)


# --------------------------------------------------------------------------- the control laws


def speed_law(
    theta: np.ndarray, v: np.ndarray, q: np.ndarray, owner: np.ndarray, q_nb: np.ndarray, v_nb: np.ndarray, p: LawParams,
    *, repulsive_only: bool = False, nb_offset: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Speed law u_i = -sum_j grad_{q_i}U . e(theta_i) - sum_j sigma1(v_i - v_j) (paper, eq. proto.1sdesign.speed).

    theta, v: (M,), q: (M, 2) the robots; owner: (E,) int robot index of each edge; q_nb (E, 2),
    v_nb (E,) the neighbour (or obstacle agent) at the other end. Returns (M,) the sum over each
    robot's edges (summed in edge order, so a robot and the simulator add the same terms in the
    same order when edges are sorted by neighbour id). With ``repulsive_only`` it is the obstacle
    form (eq. obs.speed) over projection agents. ``nb_offset`` = (dx, dy, r), each (E,): the
    offsets q_i - q_nb and their norms, if the caller has them (the simulator's neighbour search
    has); q_nb is then not read. r must be np.hypot(dx, dy) where ``phi_support`` and within
    DISTANCE_REL_TOL of it elsewhere: the commands are then exactly those from q_nb.
    """
    m = theta.shape[0]
    if nb_offset is None:
        d = q.take(owner, axis=0) - q_nb  # take(axis=0): the same numbers as q[owner], much faster
        nb_offset = (d[:, 0], d[:, 1], np.hypot(d[:, 0], d[:, 1]))
    dx, dy, r = nb_offset
    per_edge = -saturate(v.take(owner) - v_nb, p.L1, p.M1)
    # Where phi = 0 the gradient term is exactly +-0 and the edge adds -sigma1 alone, so it is
    # computed on the live edges only (the dead zone holds most of them): the sums are the same (a
    # bincount sum starts at +0, so no +-0 term, e.g. an exp underflowing to 0, changes it).
    live, ph = _phi_live(r, p, repulsive_only)
    if live.size:
        lo = owner[live]  # [] on 1-D arrays: take's numbers, cheaper on a robot's few edges
        scale = ph / r[live]  # live only at r > r0 > 0
        gx, gy = dx[live] * scale, dy[live] * scale
        # Trigonometry per robot or per edge, whichever is fewer: the same numbers either way.
        if live.size >= m:
            cos, sin = np.cos(theta)[lo], np.sin(theta)[lo]
        else:
            th = theta[lo]
            cos, sin = np.cos(th), np.sin(th)
        along = gx * cos + gy * sin
        per_edge[live] = per_edge[live] - along  # = -along - sigma1 as in the law (x - a is -a + x, to the bit)
    return np.bincount(owner, weights=per_edge, minlength=m)


def heading_law(
    theta: np.ndarray, w: np.ndarray, owner: np.ndarray, theta_nb: np.ndarray,
    theta_r: np.ndarray, theta_r_dot: np.ndarray, theta_r_ddot: np.ndarray, p: LawParams,
) -> np.ndarray:
    """Heading law tau_i = theta_r'' - sigma2(theta_i' - theta_r') - k/(n_i+1) [(n_i+1) theta_i - sum theta_j - theta_r] (eq. tauidesign).

    theta, w: (M,); theta_r, theta_r_dot, theta_r_ddot: (M,) or scalars; owner (E,), theta_nb (E,) -> (M,).
    n_i is the robot's neighbour count (robots only; obstacle agents enter through theta_r).
    """
    m = theta.shape[0]
    n1 = np.bincount(owner, minlength=m) + 1.0  # n_i + 1
    sum_nb = np.bincount(owner, weights=theta_nb, minlength=m)
    consensus = n1 * theta - sum_nb - theta_r
    return theta_r_ddot - saturate(w - theta_r_dot, p.L2, p.M2) - p.k_theta / n1 * consensus


def leader_law(v: np.ndarray, v_r: float, p: LawParams) -> np.ndarray:
    """Leader speed law u_l = -sigma1(v_l - v_r) (paper, SIMULATION, obstacle study). v: (M,) -> (M,)."""
    return -saturate(v - v_r, p.L1, p.M1)


class Commands(NamedTuple):
    u: np.ndarray  # (M,)
    tau: np.ndarray  # (M,)
    sensing: np.ndarray  # (M,) bool: at least one obstacle agent was used
    theta_ref: np.ndarray  # (M,) the theta_r the heading law used (flock reference or mean obstacle heading)


def commands(
    theta: np.ndarray, v: np.ndarray, w: np.ndarray, q: np.ndarray,
    owner: np.ndarray, q_nb: np.ndarray | None, theta_nb: np.ndarray, v_nb: np.ndarray,
    beta_owner: np.ndarray, beta: ProjectionAgents,
    theta_r: float, theta_r_rate: float, is_leader: np.ndarray, v_r: float, p: LawParams,
    *, nb_offset: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Commands:
    """Both laws for M robots from their own states, their neighbours' edges and their sensed obstacle agents.

    Own state theta, v, w (M,), q (M, 2). Robot edges (E,): owner, q_nb (E, 2), theta_nb, v_nb —
    only edges the hysteresis rule kept (``nb_offset``: see ``speed_law``). Obstacle agents (B,):
    beta_owner and ``beta`` (only the sensed ones). is_leader (M,) bool. The flock reference is
    theta_r + theta_r_rate t, passed as its current value ``theta_r`` and rate.

    While a robot senses obstacles (READINGS, Obstacles): the obstacle terms are added to its
    speed law; theta_r, theta_r' and theta_r'' in its heading law become the mean projection
    heading and the means of its rates, with the normalisation k/(n_i+1) over robot neighbours
    kept. The leader uses the leader law instead of the speed law only while it senses nothing.
    """
    m = theta.shape[0]
    u = speed_law(theta, v, q, owner, q_nb, v_nb, p, nb_offset=nb_offset)
    if beta_owner.size == 0:
        # Nobody senses an obstacle (the common case): the general branch below with every
        # obstacle sum empty, to the bit (+0.0 turns a -0.0 into +0.0 as adding the empty sum does).
        sensing = np.zeros(m, dtype=bool)
        u = np.where(is_leader, leader_law(v, v_r, p), u + 0.0) if np.count_nonzero(is_leader) else u + 0.0
        tau = heading_law(theta, w, owner, theta_nb, theta_r, theta_r_rate, 0.0, p)
        ref = np.empty(m)
        ref.fill(theta_r)  # np.full's numbers without its Python wrapper
        return Commands(u, tau, sensing, ref)
    u_obs = speed_law(theta, v, q, beta_owner, beta.q, beta.v, p, repulsive_only=True)
    n_obs = np.bincount(beta_owner, minlength=m)
    sensing = n_obs > 0
    u = u + u_obs
    u = np.where(is_leader & ~sensing, leader_law(v, v_r, p), u)

    def obstacle_mean(x: np.ndarray) -> np.ndarray:
        return np.bincount(beta_owner, weights=x, minlength=m) / np.maximum(n_obs, 1)

    ref = np.where(sensing, obstacle_mean(beta.theta), theta_r)
    ref_dot = np.where(sensing, obstacle_mean(beta.theta_dot), theta_r_rate)
    ref_ddot = np.where(sensing, obstacle_mean(beta.theta_ddot), 0.0)
    tau = heading_law(theta, w, owner, theta_nb, ref, ref_dot, ref_ddot, p)
    return Commands(u, tau, sensing, ref)


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


_NO_AGENTS = ProjectionAgents(*(_read_only(np.zeros(shape)) for shape in ((0, 2), (0, 2), 0, 0, 0, 0, 0)))


def empty_agents() -> ProjectionAgents:
    """No projection agents (B = 0); read-only, so one shared set serves every caller."""
    return _NO_AGENTS
