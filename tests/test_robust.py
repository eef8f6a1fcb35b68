"""The robust controller's pure pieces (agent/robust.py): neighbour memory with a TTL, unicycle
extrapolation, the edge rule's tolerance of a silent neighbour, commands within the theorem's
bounds. Closed forms and the paper's bounds are written here (tests/helpers/paper.py), not taken
from the module; hypothesis runs are seeded (derandomize) so a failure repeats.
"""

from __future__ import annotations

import math

import numpy as np
from helpers import paper
from hypothesis import given, settings
from hypothesis import strategies as st

from zflock import protocol
from zflock.agent import robust
from zflock.agent.brain import Brain
from zflock.config import Controller, LawParams, Leader, Obstacle, Scenario, load_scenario

DT_NS = 10_000_000  # a 0.01 s tick
NO_LIMIT = robust.CommandBounds(math.inf, math.inf, math.inf)
seeded = settings(derandomize=True, deadline=None, max_examples=200)
real = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


def state(rid: int, t_ns: int, x: float = 0.0, y: float = 0.0, theta: float = 0.0, v: float = 0.0, w: float = 0.0, tick: int | None = None):
    tick = t_ns // DT_NS if tick is None else tick
    return protocol.RobotState(run="t", tick=tick, t_ns=t_ns, id=rid, x=x, y=y, theta=theta, v=v, w=w)


def odom(k: int, x: float = 0.0, y: float = 0.0):
    return protocol.Odometry(run="t", tick=k, t_ns=k * DT_NS, id=0, x=x, y=y, theta=0.0, v=0.0, w=0.0)


def arc(x, y, theta, v, w, dt):
    """The closed form of the unicycle at constant v, w != 0 (integrate q' = v e(theta0 + w t))."""
    th = theta + w * dt
    return x + v / w * (math.sin(th) - math.sin(theta)), y - v / w * (math.cos(th) - math.cos(theta)), th


# --------------------------------------------------------------------------- 1. TTL


def test_ttl_boundary_exactly_ttl_old_is_kept_one_ns_older_is_dropped():
    """Mutants: `age < ttl` (drops the state exactly ttl old), `age <= ttl + slack` or no expiry (keeps an older one)."""
    ttl_s = 0.05
    ttl_ns = 50_000_000
    mem = robust.RobustMemory(ttl_s, NO_LIMIT)
    s = state(1, 1_000_000_000, x=3.0)
    mem.update([s], s.t_ns)
    at_ttl = mem.neighbours_at(s.t_ns + ttl_ns)
    assert [n.id for n in at_ttl] == [1], f"state {ttl_ns} ns old with ttl {ttl_s} s: {at_ttl}"
    mem.update([], s.t_ns + ttl_ns)
    assert len(mem) == 1, f"update at exactly ttl forgot the state: {mem.held}"
    assert mem.neighbours_at(s.t_ns + ttl_ns + 1) == [], f"state {ttl_ns + 1} ns old was still used (ttl {ttl_ns} ns)"
    mem.update([], s.t_ns + ttl_ns + 1)
    assert len(mem) == 0, f"update at ttl + 1 ns kept {mem.held}"


def test_a_late_older_state_never_replaces_a_newer_one_and_ties_keep_the_first():
    """Mutants: last-arrived wins (a delayed/reordered state rolls the neighbour back), tie -> last one."""
    mem = robust.RobustMemory(1.0, NO_LIMIT)
    new, late = state(2, 5 * DT_NS, x=5.0), state(2, 3 * DT_NS, x=3.0)
    mem.update([new], 5 * DT_NS)
    mem.update([late], 6 * DT_NS)
    held = mem.held[2]
    assert held is new, f"newest t_ns {new.t_ns} replaced by late t_ns {late.t_ns}: holds {held}"
    twin = state(2, 5 * DT_NS, x=9.0)
    mem.update([twin], 6 * DT_NS)
    assert mem.held[2] is new, f"two states of t_ns {new.t_ns}: the second replaced the first ({mem.held[2]})"


def test_a_state_further_ahead_than_ttl_is_not_taken_in():
    """Mutant: no future check (a sender whose clock is 10 s ahead would be used for 10 s + ttl)."""
    mem = robust.RobustMemory(0.2, NO_LIMIT)
    ahead = state(3, 10_000_000_000)
    mem.update([ahead], 0)
    assert len(mem) == 0 and mem.neighbours_at(0) == [], f"state 10 s ahead of now=0 with ttl 0.2 s taken: {mem.held}"


# --------------------------------------------------------------------------- 2. extrapolation


def test_straight_line_extrapolation_is_the_closed_form():
    """Mutants: sin/cos swapped, dt sign flipped, dt in ns not s, heading or speed left out at w = 0."""
    x0, y0, th, v = 1.0, -2.0, 0.7, 1.5
    mem = robust.RobustMemory(1.0, NO_LIMIT)
    mem.update([state(4, 0, x=x0, y=y0, theta=th, v=v)], 0)
    (s,) = mem.neighbours_at(300_000_000)  # 0.3 s later
    want = (x0 + v * 0.3 * math.cos(th), y0 + v * 0.3 * math.sin(th), th)
    got = (s.x, s.y, s.theta)
    assert np.allclose(got, want, rtol=0, atol=1e-12), f"x0={x0} y0={y0} theta={th} v={v} dt=0.3: {got} != {want}"
    assert (s.v, s.w, s.tick, s.t_ns) == (v, 0.0, 0, 300_000_000), f"v, w, source tick and time of use: {s}"


def test_circle_extrapolation_is_the_closed_form_and_goes_round():
    """Mutants: the straight line for every w, the chord along the start heading (not the mid one), theta + w dt / 2."""
    x0, y0, th, v, w = 0.0, 0.0, 0.0, 2.0, 0.5  # a circle of radius 4 about (0, 4)
    for dt in (0.01, 0.5, 2.0, math.pi / w, 2 * math.pi / w):
        got = robust.propagate(x0, y0, th, v, w, dt)
        want = arc(x0, y0, th, v, w, dt)
        assert np.allclose(got, want, rtol=0, atol=1e-12), f"v={v} w={w} dt={dt}: {got} != {want}"
        assert abs(math.hypot(float(got[0]) - 0.0, float(got[1]) - 4.0) - 4.0) < 1e-12, f"dt={dt}: off the circle {got}"
    full = robust.propagate(x0, y0, th, v, w, 2 * math.pi / w)
    assert abs(float(full[0])) < 1e-12 and abs(float(full[1])) < 1e-12, f"one full turn does not come back: {full}"


@seeded
@given(x=real, y=real, th=real, v=st.floats(-5, 5), w=st.floats(-5, 5), dt=st.floats(-2, 2))
def test_extrapolation_matches_the_arc_and_runs_back(x, y, th, v, w, dt):
    """Mutants: any error in the arc (vs the closed form where |w dt| is not tiny), a non-invertible
    step (propagating back by -dt must return the start), a sinc that blows up as w -> 0."""
    got = np.array(robust.propagate(x, y, th, v, w, dt), dtype=float)
    assert np.all(np.isfinite(got)), f"x={x} y={y} th={th} v={v} w={w} dt={dt}: {got}"
    if abs(w * dt) > 1e-3:
        want = arc(x, y, th, v, w, dt)
        assert np.allclose(got, want, rtol=0, atol=1e-9 * (1 + abs(v / w))), f"x={x} y={y} th={th} v={v} w={w} dt={dt}: {got} != {want}"
    step = math.hypot(got[0] - x, got[1] - y)
    assert step <= abs(v * dt) * (1 + 1e-12) + 1e-12, f"moved {step} > |v dt| = {abs(v * dt)} (w={w})"
    back = robust.propagate(got[0], got[1], got[2], v, w, -dt)
    assert np.allclose(back, (x, y, th), rtol=0, atol=1e-9), f"x={x} y={y} th={th} v={v} w={w} dt={dt}: back to {back}"


def test_tiny_turn_rate_is_the_straight_line():
    """Mutant: the v/w form without a straight-line case (0/0 at w = 0, cancellation at w = 1e-12)."""
    for w in (0.0, 1e-300, 1e-12, -1e-12):
        got = robust.propagate(1.0, 2.0, 0.3, 1.2, w, 0.5)
        want = (1.0 + 0.6 * math.cos(0.3), 2.0 + 0.6 * math.sin(0.3), 0.3 + w * 0.5)
        assert np.allclose(got, want, rtol=0, atol=1e-12), f"w={w}: {got} != {want}"


def test_a_current_state_is_not_extrapolated():
    """Mutants: t_ns replaced or positions recomputed at dt = 0 (a rounding of x + 0 * ... or a new Struct)."""
    mem = robust.RobustMemory(0.2, NO_LIMIT)
    s = state(5, 7 * DT_NS, x=-0.0, y=1e-300, theta=123.456, v=3.0, w=-2.0)
    mem.update([s], s.t_ns)
    (got,) = mem.neighbours_at(s.t_ns)
    assert got is s, f"state of now={s.t_ns} came back as a new object {got}"
    x, y, th = robust.propagate(s.x, s.y, s.theta, s.v, s.w, 0.0)
    assert (float(x), float(y), float(th)) == (s.x, s.y, s.theta), f"propagate by 0 s changed {s}: {(x, y, th)}"


# --------------------------------------------------------------------------- 3. silent neighbour's edge


def run_brain(brain: Brain, mem: robust.RobustMemory | None, schedule: dict[int, list], ticks: range) -> dict[int, list[int]]:
    """Lockstep by hand: the command of tick k gets the states of tick k-1 that ``schedule`` says arrived."""
    edges = {}
    for k in ticks:
        got = schedule.get(k, [])
        if mem is not None:
            mem.update(got, k * DT_NS)
            got = mem.neighbours_at(k * DT_NS)
        edges[k] = brain.decide(odom(k), got, []).neighbours
    return edges


def test_silent_neighbour_edge_is_kept_within_ttl_then_dropped():
    """Mutants: memory not consulted for a silent neighbour (edge lost on the first missing tick, as
    the plain law does), no TTL (kept for ever), the brain's `was` not carried across the silence.

    Robot 1 is an edge (rule 1 at 5.5 m) and then sits at 7 m, inside R = 8 but beyond
    R - eps2 = 6, where rule 3 never re-adds a lost edge. Its last state is tick 1's.
    """
    scn = Scenario()
    at = {1: [state(1, 0, x=5.5)], 2: [state(1, DT_NS, x=7.0)]}
    plain = run_brain(Brain(0, scn), None, at | {5: [state(1, 4 * DT_NS, x=7.0)]}, range(1, 7))
    assert plain[2] == [1] and plain[3] == [] and plain[5] == [], f"plain law's edges (the flaw fixed here): {plain}"

    ttl_s = 0.05  # 5 ticks: tick 1's state is used up to tick 6
    edges = run_brain(Brain(0, scn), robust.RobustMemory(ttl_s, NO_LIMIT), at | {8: [state(1, 7 * DT_NS, x=7.0)]}, range(1, 9))
    kept = {k: e for k, e in edges.items() if e == [1]}
    assert sorted(kept) == [1, 2, 3, 4, 5, 6], f"ttl {ttl_s} s, last state tick 1, at 7 m of R=8: edges by tick {edges}"
    assert edges[8] == [], f"after expiry at 7 m >= R - eps2 the edge must not come back (rule 3): {edges}"


def test_silent_neighbour_leaving_range_is_dropped_on_its_extrapolated_distance():
    """Mutant: the silent neighbour used where it was last heard (no extrapolation): kept at 7.5 m
    while its own motion (9.5 m/s away) has taken it past R = 8 within the TTL."""
    scn = Scenario()
    mem = robust.RobustMemory(0.2, NO_LIMIT)
    at = {1: [state(1, 0, x=5.5)], 2: [state(1, DT_NS, x=7.5, v=9.5)]}
    edges = run_brain(Brain(0, scn), mem, at, range(1, 10))
    # 7.5 + 9.5 (k - 1) 0.01 >= 8 from tick 7 on; ttl (20 ticks) is not reached
    want = {k: ([1] if k < 7 else []) for k in range(1, 10)}
    assert edges == want, f"neighbour at 7.5 m going away at 9.5 m/s, silent after tick 1: {edges} != {want}"


# --------------------------------------------------------------------------- 4. bounds and clamp


def test_command_bounds_are_the_papers_for_the_flock():
    """Mutants: n_i = N instead of N - 1, obstacles left out, spread pi instead of 2 pi, M1/M2 swapped."""
    for name in ("paper-free", "paper-obstacle"):
        scn = load_scenario(name)
        b = robust.command_bounds(scn)
        want_u, want_tau = paper.flock_bounds(scn.robots, len(scn.obstacles), 0.0, scn.params)
        assert math.isclose(b.u, want_u, rel_tol=1e-9) and math.isclose(b.tau, want_tau, rel_tol=1e-9), (
            f"{name}: N={scn.robots} obstacles={len(scn.obstacles)}: {b} != ({want_u}, {want_tau})"
        )
    p = LawParams(M1=2.0, L2=0.5, M2=0.5, k_theta=0.7)
    b = robust.command_bounds(Scenario(params=p, obstacles=[Obstacle(x=50.0, y=0.0, radius=2.0)] * 2))
    want_u, want_tau = paper.flock_bounds(15, 2, 0.0, p)
    assert math.isclose(b.u, want_u, rel_tol=1e-9) and math.isclose(b.tau, want_tau, rel_tol=1e-9), f"M1=2 M2=0.5 k=0.7, 2 obstacles: {b}"
    assert robust.command_bounds(Scenario()).feedforward == 0.0, "no obstacle, yet a feed-forward allowance"


def test_feedforward_cap_covers_the_obstacle_studys_projection_agents():
    """Mutants: a cap below what a projection agent's theta'' reaches (the clamp would then cut the law
    where the theorem allows it), e.g. without its v^2/|d|^2 term; or one far above it. Worst
    plausible robot: arena speed and turn rate, |u| at its bound, on the surface, every heading."""
    from zflock.agent import control

    scn = load_scenario("paper-obstacle")
    b = robust.command_bounds(scn)
    ar, o = scn.arena, scn.obstacles[0]
    th = np.linspace(-math.pi, math.pi, 3601)
    n = th.size
    worst = 0.0
    for u in (b.u, -b.u, 0.0):
        for w in (ar.w_max, -ar.w_max):
            q = np.tile([o.x - o.radius * (1 + 1e-9), o.y], (n, 1))
            full = np.full(n, 1.0)
            g = control.project_on_circle(q, th, ar.v_max * full, w * full, u * full, np.tile([o.x, o.y], (n, 1)), o.radius * full)
            worst = max(worst, float(np.max(np.abs(g.theta_ddot))))
    assert 0.75 * b.feedforward <= worst <= b.feedforward, f"v={ar.v_max} w=+-{ar.w_max} |u|<={b.u} r={o.radius}: |theta_hat''| {worst} vs cap {b.feedforward}"


bound_st = st.builds(robust.CommandBounds, st.floats(0.0, 500.0), st.floats(0.0, 50.0), st.floats(0.0, 100.0))
any_cmd = st.floats(allow_nan=True, allow_infinity=True)


@seeded
@given(b=bound_st, u=any_cmd, tau=any_cmd, ff=any_cmd)
def test_clamp_never_exceeds_the_bounds_and_leaves_in_bound_commands_alone(b, u, tau, ff):
    """Mutants: a clamp to the wrong bound (u's for tau), losing the sign, touching in-bound values,
    passing NaN/inf, an unlimited feed-forward, not saying it cut."""
    got = robust.clamp(u, tau, b, ff)
    tau_lim = b.tau + (min(abs(ff), b.feedforward) if math.isfinite(ff) else b.feedforward)
    info = f"bounds={b} u={u} tau={tau} theta_r''={ff}: {got}"
    assert math.isfinite(got.u) and math.isfinite(got.tau), info
    assert abs(got.u) <= b.u and abs(got.tau) <= tau_lim, info
    for c, lim, out in ((u, b.u, got.u), (tau, tau_lim, got.tau)):
        if math.isfinite(c) and abs(c) <= lim:
            assert out == c, f"in-bound command changed: {info}"
        elif math.isfinite(c):
            assert out == math.copysign(lim, c), f"out-of-bound command not cut to the bound, sign kept: {info}"
        else:
            assert out == 0.0, f"non-finite command not made 0: {info}"
    inside = all(math.isfinite(c) and abs(c) <= lim for c, lim in ((u, b.u), (tau, tau_lim)))
    assert got.clamped is not inside, f"clamped flag wrong: {info}"


def test_the_plain_laws_commands_pass_the_clamp_untouched():
    """Mutant: bounds too tight (per-edge count, spread pi): the clamp would change the paper's law on a
    normal start. Every command of 40 seeded random neighbourhoods (up to N - 1 neighbours, headings
    in [-pi, pi], theta_r in [-pi, pi]) is inside the flock's bounds."""
    scn = Scenario(leader=Leader(id=0))
    b = robust.command_bounds(scn)
    rng = np.random.default_rng(7)
    for trial in range(40):
        brain = Brain(trial % 2, scn)  # robot 0 is the leader, robot 1 a follower
        n = int(rng.integers(1, scn.robots))
        ang, r = rng.uniform(-math.pi, math.pi, n), rng.uniform(1.0, 6.0, n)
        th, v, w = rng.uniform(-math.pi, math.pi, n + 1), rng.uniform(-1, 1, n + 1), rng.uniform(-1, 1, n + 1)
        nbs = [state(j + 2, 0, x=r[j] * math.cos(ang[j]), y=r[j] * math.sin(ang[j]), theta=th[j], v=v[j], w=w[j]) for j in range(n)]
        own = protocol.Odometry(run="t", tick=0, t_ns=0, id=brain.id, x=0.0, y=0.0, theta=th[n], v=v[n], w=w[n])
        d = brain.decide(own, nbs, [])
        got = robust.clamp(d.u, d.tau, b)
        assert not got.clamped and (got.u, got.tau) == (d.u, d.tau), f"seed 7 trial {trial}: {n} neighbours, {d} cut to {got} ({b})"


def test_memory_clamp_uses_the_flocks_bounds():
    """Mutant: RobustMemory.clamp ignores the bounds it was built with."""
    scn = load_scenario("paper-free")
    mem = robust.RobustMemory.for_scenario(scn, 0.2)
    b = robust.command_bounds(scn)
    got = mem.clamp(1e6, -1e6)
    assert (got.u, got.tau, got.clamped) == (b.u, -b.tau, True), f"{got} with {b}"


# --------------------------------------------------------------------------- memory invariants


updates_st = st.lists(
    st.tuples(st.integers(0, 3), st.integers(0, 10), st.lists(st.integers(-60, 10), max_size=4)), max_size=12
)  # (robot id batch seed, now steps ahead, t offsets in ticks from now) per update


@seeded
@given(updates=updates_st, ttl_ticks=st.integers(1, 30), last=st.integers(0, 40))
def test_memory_is_the_newest_state_within_ttl_propagated(updates, ttl_ticks, last):
    """Mutants: oldest-wins, expiry at the wrong time, the wrong dt sign in use, ids unsorted, a state
    of another id mixed in. Reference: for each id the newest state offered (first of equal times)
    that was not ahead of its offer by more than ttl, used iff its age now is within +-ttl."""
    ttl_ns = ttl_ticks * DT_NS
    mem = robust.RobustMemory(ttl_ticks * 0.01, NO_LIMIT)
    now, serial, best = 0, 0, {}
    for rid, ahead, offsets in updates:
        now += ahead * DT_NS
        batch = []
        for off in offsets:
            s = state(rid, max(now + off * DT_NS, 0), x=float(serial), v=1.0, w=0.5, tick=serial)
            serial += 1
            batch.append(s)
            if s.t_ns - now <= ttl_ns and (rid not in best or s.t_ns > best[rid].t_ns):
                best[rid] = s
        mem.update(batch, now)
    now += last * DT_NS
    got = mem.neighbours_at(now)
    want = [best[j] for j in sorted(best) if abs(now - best[j].t_ns) <= ttl_ns]
    assert [(s.id, s.tick) for s in got] == [(s.id, s.tick) for s in want], f"ttl {ttl_ticks} ticks, updates {updates}, now {now}"
    for g, s in zip(got, want):
        x, y, th = robust.propagate(s.x, s.y, s.theta, s.v, s.w, (now - s.t_ns) * 1e-9)
        assert np.allclose((g.x, g.y, g.theta), (x, y, th), rtol=0, atol=1e-12) and g.t_ns == now, f"{s} at {now}: {g}"


# --------------------------------------------------------------------------- the Brain runs what the scenario selects


def test_brain_runs_the_controller_the_scenario_selects():
    """Mutants: Brain ignoring [controller] (no memory, no clamp), ``reset`` keeping the memory (a
    rejoined robot would use states of long ago), ``Decision.clamped`` never set, the clamp applied
    to the plain law."""
    robust_scn = Scenario(controller=Controller(kind="robust", ttl=0.05))
    plain, brain = Brain(0, Scenario()), Brain(0, robust_scn)
    assert plain.memory is None and brain.memory is not None and brain.memory.ttl_ns == 50_000_000, "memory by kind and ttl"
    # Robot 1 at 5.5 m: an edge by rule 1 at tick 1, silent at tick 2 (its state of tick 0 is 0.02 s old then).
    first = [state(1, 0, x=5.5)]
    got = {name: [b.decide(odom(1), first, []).neighbours, b.decide(odom(2), [], []).neighbours] for name, b in (("plain", plain), ("robust", brain))}
    assert got == {"plain": [[1], []], "robust": [[1], [1]]}, f"edges at ticks 1, 2 with robot 1 silent at tick 2: {got}"
    brain.reset()
    assert brain.decide(odom(3), [], []).neighbours == [], "after reset a remembered neighbour was still used"
    # A neighbour heading 50 rad away: the heading law's consensus term exceeds the theorem's bound.
    far = [state(1, 3 * DT_NS, x=2.0, theta=50.0)]
    b = robust.command_bounds(robust_scn)
    d, p = brain.decide(odom(4), far, []), plain.decide(odom(4), far, [])
    assert abs(p.tau) > b.tau and not p.clamped, f"plain: {p} (bound {b.tau})"
    assert d.clamped and abs(d.tau) == b.tau and abs(d.u) <= b.u, f"robust: {d} (bounds {b})"
