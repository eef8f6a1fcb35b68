"""Properties of the pure laws in agent/control.py (hypothesis for the 'for all inputs' ones)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from helpers import paper
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from zflock.agent import bounds, control
from zflock.config import LawParams
from zflock.layouts import State
from zflock.world.physics import rk4_step

P = LawParams()
finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
limits = st.tuples(st.floats(0.01, 10.0), st.floats(0.0, 10.0)).map(lambda t: (t[0], t[0] + t[1]))  # (L, M), L <= M


# --------------------------------------------------------------------------- saturation


@given(lm=limits, s=st.lists(finite, min_size=1, max_size=50))
def test_saturate_odd_bounded_identity_nondecreasing(lm, s):
    L, M = lm
    s = np.sort(np.array(s))
    out = control.saturate(s, L, M)
    assert np.array_equal(control.saturate(-s, L, M), -out), f"L={L} M={M}: not odd"
    assert np.all(np.abs(out) <= M), f"L={L} M={M}: exceeds M: {out[np.abs(out) > M]}"
    inside = np.abs(s) <= L
    assert np.array_equal(out[inside], s[inside]), f"L={L} M={M}: not the identity on [-L, L]"
    assert np.all(np.diff(out) >= 0), f"L={L} M={M}: decreasing somewhere on sorted {s}"


@given(L=st.floats(0.01, 5.0), gap=st.floats(0.01, 5.0))
def test_saturate_soft_tail_is_continuous_and_c1_at_L(L, gap):
    M = L + gap
    h = 1e-7 * max(1.0, L)
    below, at, above = control.saturate(np.array([L - h, L, L + h]), L, M)
    assert abs(above - at) <= 2 * h and abs(at - below) <= 2 * h, f"L={L} M={M}: jump at L"
    slope = (above - at) / h
    assert abs(slope - 1.0) < 1e-3, f"L={L} M={M}: slope {slope} just above L (C^1 needs 1)"
    assert control.saturate(np.array([1e9]), L, M)[0] <= M


# --------------------------------------------------------------------------- coordination function

params_strategy = st.builds(
    lambda r0, da, dA, dR, um: LawParams(r0=r0, a=r0 + da, A=r0 + da + dA, R0=r0 + da + dA + dR, U_M=um, eps1=r0, eps2=min(1.0, 0.5 * (dA + dR))),
    st.floats(0.2, 2.0), st.floats(0.5, 3.0), st.floats(0.0, 3.0), st.floats(0.5, 3.0), st.floats(0.5, 50.0),
)


@settings(max_examples=30, deadline=None)
@given(p=params_strategy)
def test_coordination_meets_p1_to_p4_and_dead_zone(p):
    r = np.linspace(0.0, p.R0 + 1.0, 4001)
    U = control.coordination(r, p)
    ulps = 1e-13 * p.U_M  # the quadrature's rounding, nothing more
    assert np.all((U >= -ulps) & (U <= p.U_M + ulps)), f"{p}: P1 0 <= U <= U_M violated: {U.min()} .. {U.max()}"
    h = 1e-6
    assert abs(control.coordination(np.array([p.r0 + h]), p)[0] - p.U_M) < 1e-6 * p.U_M, f"{p}: P3 U(r0+) != U_M"
    assert abs(control.coordination(np.array([p.R0 - h]), p)[0] - p.U_M) < 1e-6 * p.U_M, f"{p}: P4 U(R0-) != U_M"
    dead = r[(r >= p.a) & (r <= p.A)]
    assert np.all(control.coordination(dead, p) == 0.0), f"{p}: U != 0 on the dead zone [a, A]"
    # P2: C^1 on [r0, R0]: U' = phi is continuous (no jump between neighbouring samples beyond its slope).
    phi = control.phi(r, p)
    assert np.max(np.abs(np.diff(phi))) < 0.05 * control.phi_max(p) + 1e-12, f"{p}: phi jumps"


@settings(max_examples=30, deadline=None)
@given(p=params_strategy, r=st.floats(0.0, 12.0))
def test_phi_is_the_derivative_of_U(p, r):
    h = 1e-5
    assume(r > h)
    fd = (control.coordination(np.array([r + h]), p)[0] - control.coordination(np.array([r - h]), p)[0]) / (2 * h)
    ph = control.phi(np.array([r]), p)[0]
    assert abs(fd - ph) < 1e-4 * (1 + control.phi_max(p)), f"{p} r={r}: dU/dr={fd} phi={ph}"


def test_phi_signs_and_supports():
    r = np.linspace(0, 10, 2001)
    phi = control.phi(r, P)
    assert np.all(phi[(r > P.r0) & (r < P.a)] < 0), "repulsive branch must be < 0 on (r0, a)"
    assert np.all(phi[(r > P.A) & (r < P.R0)] > 0), "attractive branch must be > 0 on (A, R0)"
    assert np.all(phi[(r <= P.r0) | ((r >= P.a) & (r <= P.A)) | (r >= P.R0)] == 0)
    assert np.all(control.phi(r, P, repulsive_only=True)[r > P.a] == 0), "obstacles never attract"
    assert control.phi_max(P) == pytest.approx(np.max(np.abs(phi)), rel=1e-4)


@given(qi=hnp.arrays(float, (20, 2), elements=st.floats(-10, 10)), qj=hnp.arrays(float, (20, 2), elements=st.floats(-10, 10)))
def test_gradient_antisymmetric_and_matches_phi(qi, qj):
    g_ij = control.coordination_gradient(qi, qj, P)
    g_ji = control.coordination_gradient(qj, qi, P)
    assert np.array_equal(g_ij, -g_ji), "grad_{q_i} U(r_ij) must be -grad_{q_j} U(r_ij)"
    d = qi - qj
    r = np.hypot(d[:, 0], d[:, 1])
    expect = np.where(r[:, None] > 0, control.phi(r, P)[:, None] * d / np.where(r > 0, r, 1)[:, None], 0.0)
    assert np.allclose(g_ij, expect, rtol=1e-12, atol=0), "gradient != phi(r) (q_i - q_j) / r"


@given(x=hnp.arrays(float, st.integers(0, 300), elements=st.floats(-3, 3)))
def test_bump_kernel_equals_the_textbook_formula(x):
    """The kernel evaluates exp only inside the bump: the numbers must be those of the plain formula."""
    inside = np.abs(x) < 1.0
    xs = np.where(inside, x, 0.0)
    plain = np.where(inside, np.exp(-(xs**2) / (1.0 - xs**2)), 0.0)
    assert np.array_equal(control._bump_kernel(x), plain)


# --------------------------------------------------------------------------- edge rule


@pytest.mark.parametrize(
    "was, initial, r, expect",
    [
        # rule 1 (first tick of a robot's graph): eps1 < r < R - eps2, whatever was
        (False, True, 0.5, False),
        (False, True, 1.0, False),  # r = eps1 is not above eps1
        (False, True, 1.5, True),
        (True, True, 5.999, True),
        (True, True, 6.0, False),  # r = R - eps2
        (True, True, 7.0, False),  # rule 1 ignores the old graph
        # rule 3: an absent edge is added below R - eps2
        (False, False, 0.5, True),
        (False, False, 5.999, True),
        (False, False, 6.0, False),
        (False, False, 7.5, False),
        # rule 4: a present edge is kept while r < R; rule 2: removed at r >= R
        (True, False, 0.5, True),
        (True, False, 7.999, True),
        (True, False, 8.0, False),
        (True, False, 9.0, False),
    ],
)
def test_hysteresis_every_case(was, initial, r, expect):
    got = control.hysteresis_edges(np.array([was]), np.array([r]), np.array([initial]), P)[0]
    assert got == expect, f"was={was} initial={initial} r={r}: got {got}"


@given(
    was=hnp.arrays(bool, 40), initial=hnp.arrays(bool, 40), r=hnp.arrays(float, 40, elements=st.floats(0, 10))
)
def test_hysteresis_vectorised_equals_rules(was, initial, r):
    got = control.hysteresis_edges(was, r, initial, P)
    rule1 = (r > P.eps1) & (r < P.R - P.eps2)
    later = np.where(was, r < P.R, r < P.R - P.eps2)
    assert np.array_equal(got, np.where(initial, rule1, later))
    assert np.array_equal(control.hysteresis_edges(was, r, np.False_, P), later), "scalar 'not initial' path"


@settings(max_examples=300)
@given(r=st.floats(0.0, 12.0), rel=st.floats(-1.0, 1.0), was=st.booleans(), initial=st.booleans())
def test_distance_tolerance_outside_the_sensitive_places(r, rel, was, initial):
    """Outside phi_support phi is 0 for r and anything within the tolerance; away from the edge-rule
    thresholds the rule decides the same: so the simulator may use a cheaper norm there."""
    r2 = r * (1.0 + rel * control.DISTANCE_REL_TOL)
    a, b = np.array([r]), np.array([r2])
    if not control.phi_support(a, P)[0]:
        assert control.phi(a, P)[0] == 0.0 and control.phi(b, P)[0] == 0.0, f"r={r} r2={r2}: phi non-zero outside the support"
    if not control.near_edge_thresholds(a, P)[0]:
        w, i = np.array([was]), np.array([initial])
        assert control.hysteresis_edges(w, a, i, P)[0] == control.hysteresis_edges(w, b, i, P)[0], f"r={r} r2={r2}"


def test_gradient_is_zero_at_zero_distance_and_live_below_one():
    """Two robots at one point: no direction, so no gradient (exactly 0, not whatever memory held);
    with r0 < 1 the repulsive branch acts below r = 1 too. Mutants killed: np.divide without out=,
    where=r > 1."""
    q = np.array([[1.0, 2.0], [3.0, -1.0]])
    for _ in range(20):  # fresh allocations each time: uninitialised memory is not always 0
        assert np.array_equal(control.coordination_gradient(q, q.copy(), P), np.zeros((2, 2))), "grad at r = 0"
    near = LawParams(r0=0.5, a=2.5, A=6.0, R0=8.0, eps1=0.5, eps2=2.0)
    g = control.coordination_gradient(np.array([[0.8, 0.0]]), np.zeros((1, 2)), near)
    assert g[0, 0] == control.phi(np.array([0.8]), near)[0] < 0 and g[0, 1] == 0.0, g


def test_shared_empty_agents_cannot_be_written():
    """empty_agents() is one set shared by every caller: read-only, or one caller's write would reach all."""
    agents = control.empty_agents()
    assert all(a.size == 0 and not a.flags.writeable for a in agents), [a.flags.writeable for a in agents]
    with pytest.raises(ValueError):
        agents.v[...] = 1.0


def test_projection_heading_straight_at_the_centre_takes_the_papers_else_branch():
    """alpha = 0 (heading at the centre): the paper's rule 'theta + alpha - pi/2 if alpha > 0 else
    theta + alpha + pi/2' gives theta + pi/2. Mutant killed: alpha >= 0."""
    b = control.project_on_circle(np.zeros((1, 2)), np.zeros(1), np.ones(1), np.zeros(1), np.zeros(1), np.array([[5.0, 0.0]]), np.ones(1))
    assert b.theta[0] == np.pi / 2, b.theta


def test_sensitive_places_cover_the_support_and_thresholds():
    r = np.array([P.r0, 2.0, P.a, 4.5, P.A, 7.0, P.R0, 9.0, P.R - P.eps2, P.eps1, 0.5])
    assert control.phi_support(r, P).tolist() == [True, True, True, False, True, True, True, False, True, True, False]
    assert control.near_edge_thresholds(r, P).tolist() == [True, False, False, False, True, False, True, False, True, True, False]
    assert not control.near_edge_thresholds(np.array([P.R * (1 + 1e-6)]), P)[0]
    # the widened spans are closed at both ends (mutants: >= -> >, <= -> <)
    tol = control.DISTANCE_REL_TOL
    edges = np.array([P.r0 / (1.0 + tol), P.a / (1.0 - tol), P.A / (1.0 + tol), P.R0 / (1.0 - tol)])
    assert control.phi_support(edges, P).all(), edges
    assert not control.phi_support(np.nextafter(edges[[0, 2]], 0), P).any() and not control.phi_support(np.nextafter(edges[[1, 3]], 99), P).any()


# --------------------------------------------------------------------------- bounds of the laws

state_f = st.floats(-20, 20)


@st.composite
def law_inputs(draw):
    m = draw(st.integers(1, 6))
    e = draw(st.integers(0, 15))
    b = draw(st.integers(0, 4))
    arr = lambda shape, el=state_f: draw(hnp.arrays(float, shape, elements=el))  # noqa: E731
    owner = np.sort(draw(hnp.arrays(np.int64, e, elements=st.integers(0, m - 1))))
    beta_owner = np.sort(draw(hnp.arrays(np.int64, b, elements=st.integers(0, m - 1))))
    beta = control.ProjectionAgents(
        arr((b, 2)), arr((b, 2)), arr(b), arr(b, st.floats(-3.2, 3.2)), arr(b), arr(b), arr(b, st.floats(0, 3))
    )
    leader = np.zeros(m, bool)
    leader[draw(st.integers(0, m - 1))] = draw(st.booleans())
    return dict(
        theta=arr(m, st.floats(-3.2, 3.2)), v=arr(m), w=arr(m), q=arr((m, 2)), owner=owner, q_nb=arr((e, 2)),
        theta_nb=arr(e, st.floats(-3.2, 3.2)), v_nb=arr(e), beta_owner=beta_owner, beta=beta,
        theta_r=draw(st.floats(-3.2, 3.2)), theta_r_rate=draw(st.floats(-1, 1)), is_leader=leader,
        v_r=draw(st.floats(-2, 2)), p=P,
    )


def test_the_papers_constants_as_readings_gives_them():
    """I0 and p1, p2 from an independent quadrature (tests/helpers/paper.py) equal READINGS.md's
    numbers and the code's bump; the peak of phi is p1 at s0. Mutants killed: h1 = a - r0, I0 off,
    phi_max taking min(|p1|, |p2|) (with unequal widths below)."""
    assert paper.I0 == pytest.approx(1.20690, abs=5e-6) and control.I0 == pytest.approx(paper.I0, rel=1e-12), (paper.I0, control.I0)
    p1, p2 = paper.bump_peaks(P)
    assert (round(p1, 4), round(p2, 4)) == (-12.4285, 12.4285), (p1, p2)
    b = control.bump(P)
    assert (b.p1, b.p2) == (pytest.approx(p1, rel=1e-12), pytest.approx(p2, rel=1e-12)) and control.phi(np.array([b.s0]), P)[0] == b.p1
    uneven = LawParams(r0=1.0, a=2.0, A=6.0, R0=8.0, eps1=1.0, eps2=1.0)  # h1 = 0.5, h2 = 1: |p1| = 2 |p2|
    assert control.phi_max(uneven) == pytest.approx(paper.phi_max(uneven), rel=1e-12) == 2 * paper.bump_peaks(uneven)[1]


def test_the_literal_i0_is_the_200_point_quadrature_to_the_last_bit():
    """control.I0 is written out (robots skip the eigenproblem at import); it must be what the
    code's own rule gives, bit for bit, and the bump's full integral is exactly it. Kills: a
    literal one ulp off (the laws would no longer use the quadrature they document), a rule of
    another order."""
    x, w = control.gauss_legendre()
    assert x.shape == w.shape == (200,) and not x.flags.writeable, (x.shape, x.flags.writeable)
    assert control.I0 == float(np.sum(w * np.exp(-(x**2) / (1.0 - x**2)))), control.I0
    assert control._bump_integral(np.array([1.0, 5.0]))[0] == control.I0


@settings(max_examples=50, deadline=None)
@given(p=params_strategy, n=st.integers(0, 30), n_obs=st.integers(0, 5), ddot=st.floats(-50, 50), spread=st.floats(0, 20))
def test_bounds_are_the_papers_formulas(p, n, n_obs, ddot, spread):
    """bounds.speed_bound / heading_bound against the formulas derived in tests/helpers/paper.py.
    Mutants killed: n_i + n_obs -> n_i - n_obs or n_i alone, + M1 dropped, abs() dropped, k_theta missing."""
    p = msgspec.structs.replace(p, M1=1.7, L2=0.5, M2=0.6, k_theta=2.5)  # distinct constants: a swapped name shows
    got_u = float(bounds.speed_bound(n, n_obs, p))
    assert got_u == pytest.approx(float(paper.speed_bound(n + n_obs, p)), rel=1e-9), f"{p} n={n} n_obs={n_obs}: {got_u}"
    got_tau = float(bounds.heading_bound(ddot, spread, p))
    assert got_tau == pytest.approx(float(paper.heading_bound(ddot, spread, p)), rel=1e-12), f"{p} ddot={ddot} spread={spread}: {got_tau}"


def test_the_bounds_are_attained():
    """The bounds are tight, so a law larger than the paper's (or a bound smaller) fails at once.
    u: one neighbour at the peak of repulsion s0, straight behind (the robot heads away from it),
    the neighbour much faster (sigma1 at -M1): u = |p1| + M1. tau: theta_r'' > 0, w far below
    theta_r', every heading difference -spread: tau = theta_r'' + M2 + k_theta spread."""
    b = control.bump(P)
    z = np.zeros(1)
    u = control.speed_law(z, z, np.array([[b.s0, 0.0]]), np.zeros(1, np.int64), np.zeros((1, 2)), np.array([10.0]), P)
    want = float(paper.speed_bound(1, P))
    assert u[0] == pytest.approx(want, rel=1e-12), f"u {u[0]} vs the bound (|p1| + M1) {want}"
    spread, ddot = 0.7, 0.4
    tau = control.heading_law(np.array([0.0]), np.array([-10.0]), np.zeros(2, np.int64), np.array([spread, spread]), np.array([spread]),
                              np.array([0.0]), np.array([ddot]), P)
    want = float(paper.heading_bound(ddot, spread, P))
    assert tau[0] == pytest.approx(want, rel=1e-12), f"tau {tau[0]} vs the bound {want}"


@settings(max_examples=300, deadline=None)
@given(inp=law_inputs())
def test_commands_within_the_paper_bounds(inp):
    """Every command within the paper's bound for its own n_i (robot edges + sensed agents), the
    bound derived independently (tests/helpers/paper.py), not the code's ``bounds``."""
    cmd = control.commands(**inp)
    m = inp["theta"].size
    n = np.bincount(inp["owner"], minlength=m)
    n_obs = np.bincount(inp["beta_owner"], minlength=m)
    bound_u = paper.speed_bound(n + n_obs, P)
    # The leader's own law, used while it senses nothing, is bounded by M1 alone.
    bound_u = np.where(inp["is_leader"] & (n_obs == 0), np.maximum(bound_u, P.M1), bound_u)
    assert np.all(np.abs(cmd.u) <= bound_u * (1 + 1e-12) + 1e-12), f"|u|={np.abs(cmd.u)} bound={bound_u} inputs={inp}"
    theta = inp["theta"]
    spread = np.abs(theta - cmd.theta_ref)
    np.maximum.at(spread, inp["owner"], np.abs(theta[inp["owner"]] - inp["theta_nb"]))
    ref_ddot = np.where(n_obs > 0, np.bincount(inp["beta_owner"], inp["beta"].theta_ddot, m) / np.maximum(n_obs, 1), 0.0)
    bound_tau = paper.heading_bound(ref_ddot, spread, P)
    assert np.all(np.abs(cmd.tau) <= bound_tau * (1 + 1e-12) + 1e-12), f"|tau|={np.abs(cmd.tau)} bound={bound_tau} inputs={inp}"


@settings(max_examples=100, deadline=None)
@given(inp=law_inputs())
def test_precomputed_offsets_give_identical_commands(inp):
    """The simulator hands speed_law its own q_i - q_nb: the commands must be bit for bit the same."""
    d = inp["q"][inp["owner"]] - inp["q_nb"]
    offset = (d[:, 0].copy(), d[:, 1].copy(), np.hypot(d[:, 0], d[:, 1]))
    a = control.commands(**inp)
    b = control.commands(**{**inp, "q_nb": None}, nb_offset=offset)
    assert np.array_equal(a.u, b.u) and np.array_equal(a.tau, b.tau), f"inputs={inp}"


@settings(max_examples=200, deadline=None)
@given(inp=law_inputs(), repulsive=st.booleans())
def test_speed_law_equals_the_textbook_form_bit_for_bit(inp, repulsive):
    """speed_law skips dead-zone gradients and takes trig per robot: the sums must not change a bit."""
    theta, v, q, owner, q_nb, v_nb = (inp[k] for k in ("theta", "v", "q", "owner", "q_nb", "v_nb"))
    q_nb = np.where(np.arange(len(owner))[:, None] % 3 == 0, q[owner], q_nb)  # some edges at r = 0
    got = control.speed_law(theta, v, q, owner, q_nb, v_nb, P, repulsive_only=repulsive)
    grad = control.coordination_gradient(q[owner], q_nb, P, repulsive_only=repulsive)
    along = grad[:, 0] * np.cos(theta[owner]) + grad[:, 1] * np.sin(theta[owner])
    per_edge = -along - control.saturate(v[owner] - v_nb, P.L1, P.M1)
    expect = np.bincount(owner, weights=per_edge, minlength=theta.size)
    assert np.array_equal(got, expect), f"got {got} expected {expect} for {inp}"


@settings(max_examples=200, deadline=None)
@given(inp=law_inputs())
def test_commands_equal_the_papers_laws_written_out(inp):
    """commands() against the laws composed here from their textbook parts (READINGS): robot edges
    with both branches of U, obstacle agents with the repulsive branch only, the leader law only
    while sensing nothing, and theta_r, theta_r', theta_r'' replaced by the means over the sensed
    agents. Mutants killed: obstacles attracting (repulsive_only dropped or False), the speed
    law's default made repulsive, the leader condition, the reference means, w + theta_r'."""
    m = inp["theta"].size
    theta, v, w, q = inp["theta"], inp["v"], inp["w"], inp["q"]
    owner, bo, beta = inp["owner"], inp["beta_owner"], inp["beta"]

    def edge_sum(own, q_other, v_other, repulsive):
        grad = control.coordination_gradient(q[own], q_other, P, repulsive_only=repulsive)
        along = grad[:, 0] * np.cos(theta[own]) + grad[:, 1] * np.sin(theta[own])
        return np.bincount(own, weights=-along - control.saturate(v[own] - v_other, P.L1, P.M1), minlength=m)

    n_obs = np.bincount(bo, minlength=m)
    sensing = n_obs > 0
    follower = edge_sum(owner, inp["q_nb"], inp["v_nb"], False) + edge_sum(bo, beta.q, beta.v, True)
    u = np.where(inp["is_leader"] & ~sensing, -control.saturate(v - inp["v_r"], P.L1, P.M1), follower)

    def mean(x, default):
        return np.where(sensing, np.bincount(bo, weights=x, minlength=m) / np.maximum(n_obs, 1), default)

    ref, ref_dot, ref_ddot = mean(beta.theta, inp["theta_r"]), mean(beta.theta_dot, inp["theta_r_rate"]), mean(beta.theta_ddot, 0.0)
    n1 = np.bincount(owner, minlength=m) + 1.0
    consensus = n1 * theta - np.bincount(owner, weights=inp["theta_nb"], minlength=m) - ref
    tau = ref_ddot - control.saturate(w - ref_dot, P.L2, P.M2) - P.k_theta / n1 * consensus
    got = control.commands(**inp)
    assert got.sensing.dtype == bool and np.array_equal(got.sensing, sensing), got.sensing
    assert np.allclose(got.u, u, rtol=1e-12, atol=1e-12) and np.allclose(got.tau, tau, rtol=1e-12, atol=1e-12), f"u {got.u} vs {u}, tau {got.tau} vs {tau}"
    assert np.array_equal(got.theta_ref, ref), (got.theta_ref, ref)
    if not bo.size:  # "to the bit" (commands' comment): -0.0 + 0.0 is +0.0, as adding the empty obstacle sum gives
        assert not np.any(np.signbit(got.u) & (got.u == 0) & ~inp["is_leader"]), got.u


def test_saturate_with_l_equal_m_is_the_clip_and_phi_repulsive_is_phi_below_a():
    """L = M (the READINGS default) is the plain clip; the repulsive-only phi is phi's own (r0, a)
    branch for any widths. Mutants killed: L >= M -> L > M (0/0 in the tail), (r - s0) * h1, r + s0."""
    assert control.saturate(np.array([2.0, -3.0, 0.5]), 1.0, 1.0).tolist() == [1.0, -1.0, 0.5]
    for p in (LawParams(r0=1.0, a=4.0, A=6.0, R0=8.0, eps1=1.0, eps2=2.0), LawParams(r0=0.5, a=1.5, A=6.0, R0=8.0, eps1=0.5, eps2=2.0)):
        r = np.linspace(0.0, p.a + 1.0, 501)
        full = control.phi(r, p)
        rep = control.phi(r, p, repulsive_only=True)
        assert np.array_equal(rep[r < p.a], full[r < p.a]) and np.all(rep[r >= p.a] == 0) and rep.min() < 0, p


def test_leader_law():
    v = np.array([0.2, 0.0, 5.0, -3.0, 0.7])
    u = control.leader_law(v, 0.2, P)
    assert u[0] == 0.0, "no correction at v = v_r"
    assert u[1] == pytest.approx(0.2) and u[4] == pytest.approx(-0.5), "linear inside [-L1, L1]"
    assert u[2] == -P.M1 and u[3] == P.M1, "saturated at M1 far from v_r"


def test_leader_uses_its_law_only_while_sensing_nothing():
    z = np.zeros(0, np.int64)
    one = dict(theta=np.array([0.3]), v=np.array([1.0]), w=np.zeros(1), q=np.zeros((1, 2)), owner=z, q_nb=np.zeros((0, 2)),
               theta_nb=np.zeros(0), v_nb=np.zeros(0), theta_r=0.0, theta_r_rate=0.0, is_leader=np.array([True]), v_r=0.2, p=P)
    free = control.commands(beta_owner=z, beta=control.empty_agents(), **one)
    assert free.u[0] == pytest.approx(-0.8) and not free.sensing[0]
    agent = control.project_on_circle(np.zeros((1, 2)), np.array([0.3]), np.ones(1), np.zeros(1), np.zeros(1), np.array([[2.5, 0.0]]), np.ones(1))
    sensed = control.commands(beta_owner=np.zeros(1, np.int64), beta=agent, **one)
    follower = control.speed_law(one["theta"], one["v"], one["q"], np.zeros(1, np.int64), agent.q, agent.v, P, repulsive_only=True)
    assert sensed.sensing[0] and sensed.u[0] == follower[0], "while sensing, the leader follows the obstacle law"
    assert sensed.theta_ref[0] == agent.theta[0], "theta_r becomes the mean projection heading"


# --------------------------------------------------------------------------- projection agents


@given(
    q=hnp.arrays(float, (10, 2), elements=st.floats(-10, 10)),
    theta=hnp.arrays(float, 10, elements=st.floats(-10, 10)),
    v=hnp.arrays(float, 10, elements=st.floats(-3, 3)),
    radius=st.floats(0.2, 3.0),
)
def test_projection_on_circle_and_velocity(q, theta, v, radius):
    centre = np.array([[1.0, -2.0]]).repeat(10, 0)
    dist = np.hypot(*(q - centre).T)
    assume(np.all(dist > radius * 1.01))
    b = control.project_on_circle(q, theta, v, np.zeros(10), np.zeros(10), centre, np.full(10, radius))
    on = np.hypot(*(b.q - centre).T)
    assert np.allclose(on, radius, rtol=1e-12), f"projection not on the circle: {on}"
    assert np.allclose(b.distance, dist - radius, rtol=1e-12, atol=1e-12)
    a = (q - centre) / dist[:, None]
    e = np.stack([np.cos(theta), np.sin(theta)], 1)
    pe = e - np.sum(e * a, 1)[:, None] * a
    assert np.allclose(b.velocity, (radius / dist * v)[:, None] * pe, atol=1e-12), "velocity != mu P v e(theta)"
    assert np.allclose(np.abs(b.v), np.hypot(*b.velocity.T), atol=1e-12), "|v_hat| != |velocity|"
    bearing = np.arctan2(*(centre - q)[:, ::-1].T)
    off = bounds.wrap_angle(b.theta - bearing)
    assert np.allclose(np.abs(off), np.pi / 2, atol=1e-9), "heading is the bearing -+ pi/2"
    assert np.all(np.abs(bounds.wrap_angle(b.theta - theta)) <= np.pi / 2 + 1e-9), "heading near the robot's"


@pytest.mark.parametrize("u, w", [(0.0, 0.0), (0.3, 0.0), (-0.2, 0.4), (0.5, -0.7)])
def test_projection_rates_match_finite_differences_along_a_trajectory(u, w):
    """theta_dot, theta_ddot and the velocity equal the time derivatives of the bearing and of q_hat."""
    centre, radius = np.array([[6.0, 2.0]]), np.array([1.0])
    s = State(np.array([0.0]), np.array([0.0]), np.array([0.2]), np.array([0.8]), np.array([w]))
    h = 1e-3
    traj = [s]
    for _ in range(600):
        traj.append(rk4_step(traj[-1], np.array([u]), np.zeros(1), h))
    q = np.array([[t.x[0], t.y[0]] for t in traj])
    agents = [control.project_on_circle(q[k : k + 1], t.theta, t.v, t.w, np.array([u]), centre, radius) for k, t in enumerate(traj)]
    bearing = np.unwrap(np.arctan2(centre[0, 1] - q[:, 1], centre[0, 0] - q[:, 0]))
    qhat = np.array([a.q[0] for a in agents])
    for k in range(100, 600, 50):
        fd1 = (bearing[k + 1] - bearing[k - 1]) / (2 * h)
        fd2 = (bearing[k + 1] - 2 * bearing[k] + bearing[k - 1]) / h**2
        fdq = (qhat[k + 1] - qhat[k - 1]) / (2 * h)
        a = agents[k]
        assert a.theta_dot[0] == pytest.approx(fd1, abs=1e-5), f"u={u} w={w} k={k}: theta_dot"
        assert a.theta_ddot[0] == pytest.approx(fd2, abs=1e-4), f"u={u} w={w} k={k}: theta_ddot"
        assert np.allclose(a.velocity[0], fdq, atol=1e-5), f"u={u} w={w} k={k}: velocity {a.velocity[0]} vs {fdq}"


def test_wrap_angle_range():
    x = np.array([-7.0, -math.pi, 0.0, math.pi, 3 * math.pi + 0.1, 100.0])
    w = bounds.wrap_angle(x)
    assert np.all((w > -math.pi - 1e-12) & (w <= math.pi + 1e-12))
    assert np.allclose(np.cos(w), np.cos(x)) and np.allclose(np.sin(w), np.sin(x))
