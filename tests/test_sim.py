"""The vectorised simulator: equal to N Brains, exact Verlet lists and goal hints, the paper's goals,
its recording, and the ``zflock sim`` command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
from helpers import by_tick, lasting, paper, read_recording, record_sim, zflock
from mcap.reader import make_reader

from zflock import config, protocol
from zflock.agent import control, robust
from zflock.agent.brain import Brain
from zflock.config import load_scenario, parse_scenario, to_toml
from zflock.errors import ScenarioError
from zflock.layouts import State, initial_state
from zflock.world import sim, tick
from zflock.world.goals import GoalTracker, check_precondition, goals_table

# A small flock that exercises everything the model has: two obstacles sensed for hundreds of
# ticks, a leader, a rotating reference, and fast robots with a tight u limit, so that edges
# are made and broken and both limits clip.
EQ_TOML = """
name = "eq-check"
seed = 5
[params]
theta_r = 0.3
theta_r_rate = 0.01
[timing]
dt = 0.05
duration = 20.0
[limits]
u_max = 0.4
tau_max = 2.0
[leader]
id = 2
v_r = 0.8
[[obstacles]]
x = 8.0
y = 4.0
radius = 1.5
[[obstacles]]
x = 16.0
y = 9.0
radius = 1.0
[init]
layout = "random"
robots = 7
spacing = 3.0
link = 5.8
theta_range = [-3.14, 3.14]
speed_range = [0.5, 2.5]
"""

REQUIRED_JSON_KEYS = {
    "t_heading_s", "t_speed_s", "d_min", "connected", "max_abs_u", "max_abs_tau", "bound_u", "bound_tau",
    "obstacle_clearance", "robots", "ticks", "precondition_ok",
}


def record(scn, tmp_path: Path, run: str = "t", **kw) -> tuple[sim.SimResult, Path]:
    path = tmp_path / f"{run}.mcap"
    return record_sim(scn, path, run=run, **kw), path


# --------------------------------------------------------------------------- the information model


def test_equals_a_per_robot_brain_loop(brain_reference, tmp_path):
    scn = parse_scenario(EQ_TOML)
    ref = brain_reference(scn, scn.ticks)
    res, path = record(scn, tmp_path, keep_trajectory=True)
    diff = float(np.max(np.abs(res.trajectory - ref.states)))
    assert diff <= 1e-12, f"{scn.name} seed={scn.seed}: trajectories differ by {diff}"
    cmds = by_tick(read_recording(path)["robot/*/cmd"])
    u = np.array([[cmds[k][i].u for i in range(scn.robots)] for k in range(scn.ticks)])
    tau = np.array([[cmds[k][i].tau for i in range(scn.robots)] for k in range(scn.ticks)])
    assert np.max(np.abs(u - ref.u)) <= 1e-12 and np.max(np.abs(tau - ref.tau)) <= 1e-12, "commands differ"
    for k in range(scn.ticks):
        for i in range(scn.robots):
            c = cmds[k][i]
            assert c.neighbours == ref.neighbours[k][i], f"tick {k} robot {i}: N_i {c.neighbours} != {ref.neighbours[k][i]}"
            assert c.obstacles == ref.obstacles[k][i], f"tick {k} robot {i}: obstacles"
    # The scenario must really exercise what it claims to.
    sensed = sum(len(o) for tick in ref.obstacles for o in tick)
    sets = [[set(n) for n in tick] for tick in ref.neighbours]
    added = sum(len(b - a) for t0, t1 in zip(sets[1:], sets[2:]) for a, b in zip(t0, t1))
    removed = sum(len(a - b) for t0, t1 in zip(sets[1:], sets[2:]) for a, b in zip(t0, t1))
    assert sensed > 100 and added > 0 and removed > 0, f"coverage: agents {sensed}, edges added {added}, removed {removed}"
    assert res.goals.clips_u > 0 and res.goals.clips_tau > 0, "the limits should clip in this scenario"
    # Every command within the paper's bound for its own neighbours and agents (the run-wide
    # bound_u assumes N - 1 neighbours and is never approached: this one is).
    p = scn.params
    n_edges = np.array([[len(cmds[k][i].neighbours) + len(cmds[k][i].obstacles) for i in range(scn.robots)] for k in range(scn.ticks)])
    leader_free = np.array([[i == scn.leader.id and not cmds[k][i].obstacles for i in range(scn.robots)] for k in range(scn.ticks)])
    bound_u = np.where(leader_free, np.maximum(paper.speed_bound(n_edges, p), p.M1), paper.speed_bound(n_edges, p))
    used = np.abs(u) / np.maximum(bound_u, 1e-300)
    assert used.max() <= 1 + 1e-12, f"u beyond the paper's per-robot bound at (tick, robot) {np.unravel_index(used.argmax(), used.shape)}: {used.max()}"
    assert used.max() > 0.3, f"the scenario should come near the per-robot u bound: at most {used.max():.3f} of it"


def robust_brain_loop(scn, ticks: int) -> tuple[np.ndarray, np.ndarray, int]:
    """N ``Brain``s as lockstep robots on a perfect radio: the world's own messages (``world.tick``:
    agents, odometry, limits, RK4), every other robot's tick k-1 state with its true ``t_ns`` (tick 0:
    the tick-0 states). (K, N, 5) states, (K, N) tau, and how many commands the clamp cut."""
    n, dt = scn.robots, scn.timing.dt
    st, applied, obstacles = initial_state(scn), tick.nothing_applied(n), tick.Obstacles(scn)
    brains = [Brain(i, scn) for i in range(n)]
    prev, traj, taus, cut = None, [], [], 0
    for k in range(ticks):
        t_ns = tick.tick_time_ns(k, dt)
        betas, odoms = tick.robot_messages("r", k, t_ns, st, applied, obstacles.sense(st, applied.u))
        now = [protocol.RobotState(run="r", tick=k, t_ns=t_ns, id=o.id, x=o.x, y=o.y, theta=o.theta, v=o.v, w=o.w) for o in odoms]
        heard = now if prev is None else prev
        u, tau = np.zeros(n), np.zeros(n)
        for i, od in enumerate(odoms):
            d = brains[i].decide(od, [s for s in heard if s.id != i], betas[i].agents if i in betas else [])
            u[i], tau[i], cut = d.u, d.tau, cut + d.clamped
        traj.append(np.stack(st, axis=1))
        taus.append(tau)
        prev = now
        st, applied = tick.step(st, u, tau, scn.limits, dt)
    return np.array(traj), np.array(taus), cut


@pytest.mark.parametrize("headings", ["[-3.14, 3.14]", "[-20.0, 20.0]"], ids=["eq-check", "wide-headings"])
def test_robust_controller_equals_robust_brains(headings):
    """``[controller] kind = "robust"``: the vectorised sim is N robust Brains (extrapolated
    neighbours, clamped commands). Wide continuous headings make the plain heading law exceed the
    theorem's tau bound, so the clamp works (also while sensing: its feed-forward allowance).
    Kills: sim ignoring the kind (plain trajectory), extrapolating by the wrong dt or sign, not
    clamping or clamping to the wrong bound, a feed-forward summed in another order."""
    text = EQ_TOML.replace("theta_range = [-3.14, 3.14]", f"theta_range = {headings}") + '[controller]\nkind = "robust"\n'
    scn = parse_scenario(text)
    ref, ref_tau, cut = robust_brain_loop(scn, scn.ticks)
    res = sim.simulate(scn, keep_trajectory=True)
    diff = float(np.max(np.abs(res.trajectory - ref)))
    assert diff <= 1e-12, f"{scn.name} headings {headings} seed={scn.seed}: robust sim vs robust Brains differ by {diff}"
    plain = sim.simulate(msgspec.structs.replace(scn, controller=config.Controller()), keep_trajectory=True)
    moved = float(np.max(np.abs(plain.trajectory - ref)))
    assert moved > 1e-6, f"headings {headings}: robust and plain trajectories differ by only {moved}"
    bound = res.goals.bound_tau  # the theorem's, without the feed-forward term
    if headings == "[-20.0, 20.0]":
        assert cut > 0 and plain.goals.max_abs_tau > 1.5 * bound, f"wide headings: {cut} clamped, plain max |tau| {plain.goals.max_abs_tau} vs {bound}"
        cap = bound + robust.command_bounds(scn).feedforward  # the clamp's limit at most: bound + the capped feed-forward
        assert res.goals.max_abs_tau <= cap, f"wide headings, robust: max |tau| {res.goals.max_abs_tau} above {cap}"
        assert float(np.max(np.abs(ref_tau))) == pytest.approx(res.goals.max_abs_tau, rel=1e-12), "the Brains' max |tau|"


def test_first_tick_uses_the_t0_states_by_rule_one_and_the_second_keeps_them():
    """The paper's start: tick 0's edges are G(0) by rule 1 on the tick-0 states (exchanged before
    the first command), not none; tick 1 goes on with hysteresis (rules 3-4) from them. Mutants
    killed: tick 0 without edges (the old start), rule 1 re-applied at tick 1, edges unsorted."""
    scn = load_scenario("paper-free", seed=1)
    st0 = initial_state(scn)
    graphs = sim._Graphs(scn.robots, scn.params, sim.SKIN)
    src, dst, (dx, _dy, r0), _ = graphs.step(st0, None)
    p = scn.params
    # Rule 1 exactly: the edges are every ordered pair with eps1 < r < R - eps2, no fewer, no more.
    # (``np.all`` over the edges alone passed a mutant that made no edges at all.)
    i, j = np.nonzero(~np.eye(scn.robots, dtype=bool))
    r = np.hypot(st0.x[i] - st0.x[j], st0.y[i] - st0.y[j])
    rule1 = {(a, b) for a, b, d in zip(i.tolist(), j.tolist(), r) if p.eps1 < d < p.R - p.eps2}
    got = set(zip(src.tolist(), dst.tolist()))
    assert len(rule1) > scn.robots and got == rule1, f"paper-free seed 1 tick 0: edges {sorted(got)[:10]}..., rule 1 gives {sorted(rule1)[:10]}..."
    assert np.array_equal(dx, st0.x[src] - st0.x[dst]), "tick 0's offsets are between tick-0 states"
    assert graphs.started.all()
    # Tick 1 from X_0 again: hysteresis keeps every edge (r < R) and adds those with r < R - eps2 (here: none new).
    src1, dst1, _, _ = graphs.step(st0, st0)
    assert set(zip(src1.tolist(), dst1.tolist())) == rule1 | {(a, b) for a, b, d in zip(i.tolist(), j.tolist(), r) if d < p.R - p.eps2}
    assert np.all(np.diff(src * scn.robots + dst) > 0), "edges sorted by (owner, neighbour id)"


@pytest.mark.parametrize("skin", [0.02, 1e6])
@pytest.mark.parametrize("fast", [False, True], ids=["random-150", "fast-steps"])
def test_verlet_list_changes_nothing(monkeypatch, skin, fast):
    """A list rebuilt every few ticks (tiny skin) or never (all pairs) gives bit-identical runs;
    ``fast`` moves robots farther than the skin in one step (the list must widen at once)."""
    scn = load_scenario("random", robots=40 if fast else 150, seed=4)
    timing = dict(duration=40.0, dt=0.5) if fast else dict(duration=3.0, dt=0.01)
    init = msgspec.structs.replace(scn.init, speed_range=(2.0, 4.0)) if fast else scn.init
    scn = msgspec.structs.replace(scn, init=init, timing=msgspec.structs.replace(scn.timing, **timing))
    base = sim.simulate(scn, keep_trajectory=True)
    monkeypatch.setattr(sim, "SKIN", skin)
    other = sim.simulate(scn, keep_trajectory=True)
    assert base.rebuilds > 1, "the default skin should rebuild during this run"
    assert np.array_equal(base.trajectory, other.trajectory), f"skin={skin} fast={fast}: trajectories differ"
    assert base.goals == other.goals, f"skin={skin} fast={fast}: goals differ"


@pytest.mark.parametrize("toml", [EQ_TOML, None], ids=["eq-check", "random-120"])
def test_goal_hints_equal_an_unhinted_tracker_fed_from_the_recording(toml, tmp_path):
    """edges_removed / d_min shortcuts must give exactly what the tracker finds by itself."""
    if toml is None:
        scn = load_scenario("random", robots=120, seed=2)
        scn = lasting(scn, 4.0)
    else:
        scn = parse_scenario(toml)
    res, path = record(scn, tmp_path)
    chans = read_recording(path)
    odom, cmd = by_tick(chans["robot/*/odom"]), by_tick(chans["robot/*/cmd"])
    beta = by_tick(chans.get("robot/*/beta", []))
    n = scn.robots
    tracker = GoalTracker(scn, check_precondition(scn, initial_state(scn)))
    for k in range(scn.ticks):
        o = [odom[k][i] for i in range(n)]
        state = State(*(np.array([getattr(m, f) for m in o]) for f in ("x", "y", "theta", "v", "w")))
        c = [cmd[k][i] for i in range(n)]
        src = np.array([m.id for m in c for _ in m.neighbours], dtype=np.int64)
        dst = np.array([j for m in c for j in m.neighbours], dtype=np.int64)
        ddot = np.array([a.theta_ddot for i in sorted(beta.get(k, {})) for a in beta[k][i].agents])
        tracker.update(
            k, o[0].t_ns, state, np.array([m.u for m in c]), np.array([m.tau for m in c]), src, dst,
            beta_theta_ddot=ddot, clipped_u=sum(m.u_clipped for m in o), clipped_tau=sum(m.tau_clipped for m in o),
        )
    assert tracker.result() == res.goals, f"{scn.name}: hinted {res.goals} != unhinted {tracker.result()}"


def test_final_state_is_the_state_at_the_end():
    scn = load_scenario("paper-obstacle", seed=2)
    short = lasting(scn, 1.0)
    longer = lasting(scn, 1.02)
    a = sim.simulate(short, keep_trajectory=True)
    b = sim.simulate(longer, keep_trajectory=True)
    assert a.trajectory.shape == (100, 15, 5) and b.trajectory.shape == (102, 15, 5)
    assert np.array_equal(np.stack(a.final, 1), b.trajectory[100]), "final is X_K, after the last tick's step"
    assert np.array_equal(a.trajectory, b.trajectory[:100])


def test_zero_ticks_is_refused():
    scn = lasting(load_scenario("paper-free"), 0.004)
    with pytest.raises(ScenarioError, match="shorter than one tick"):
        sim.simulate(scn)


# --------------------------------------------------------------------------- the paper's goals


def assert_goals(g, scn, label):
    p = scn.params
    end = scn.timing.duration
    assert g.precondition_ok, f"{label}: precondition"
    assert g.collisions == 0 and g.d_min > p.r0, f"{label}: d_min {g.d_min} (r0 {p.r0})"
    assert g.connected, f"{label}: graph disconnected"
    # The bounds as the paper derives them (tests/helpers/paper.py), not as the code computes them.
    want_u, want_tau = paper.flock_bounds(g.robots, len(scn.obstacles), 0.0, p)
    assert g.bound_u == pytest.approx(want_u, rel=1e-9) and g.bound_tau >= want_tau * (1 - 1e-12), (
        f"{label}: bounds {g.bound_u}, {g.bound_tau} vs the paper's {want_u}, {want_tau}")
    assert g.max_abs_u <= want_u and g.max_abs_tau <= g.bound_tau, f"{label}: commands beyond the bounds {g}"
    assert g.t_heading_s is not None and g.t_heading_s < 0.9 * end, f"{label}: headings not converged ({g.t_heading_s})"
    assert g.t_speed_s is not None and g.t_speed_s < 0.9 * end, f"{label}: speeds not converged ({g.t_speed_s})"
    if scn.obstacles:
        assert g.obstacle_contacts == 0 and g.obstacle_clearance > 0, f"{label}: obstacle clearance {g.obstacle_clearance}"


GOLDEN_FREE = (13.39, 10.65, 2.66)  # paper-free seed 1 (tick 0 on G(0)): t_heading_s, t_speed_s, d_min to 2 places
GOLDEN_OBSTACLE = (99.6, 121.2, 2.60, 0.29)  # paper-obstacle seed 1: the same to 1 place, and obstacle clearance


def reference_goals(scn, brain_reference) -> tuple:
    """The golden numbers from the per-robot reference loop (tests/conftest.py: one Brain per robot,
    world loop in plain Python), by the definitions of world/goals.py's docstring computed here:
    the first time after the last tick violating a tolerance, and the minimum pairwise distance."""
    ref = brain_reference(scn, scn.ticks)
    p, dt = scn.params, scn.timing.dt
    t = np.arange(scn.ticks) * dt
    dev = np.angle(np.exp(1j * (ref.states[..., 2] - (p.theta_r + p.theta_r_rate * t)[:, None])))
    bad_heading = np.flatnonzero(np.any(np.abs(dev) >= 0.01, axis=1))
    v = ref.states[..., 3]
    bad_speed = np.flatnonzero(v.max(axis=1) - v.min(axis=1) >= 0.01)
    q = ref.states[..., :2]
    gaps = np.hypot(*(q[:, :, None, :] - q[:, None, :, :]).transpose(3, 0, 1, 2)) + np.eye(scn.robots) * 1e9
    out = (round((bad_heading[-1] + 1) * dt, 9), round((bad_speed[-1] + 1) * dt, 9), float(gaps.min()))
    if scn.obstacles:
        o = scn.obstacles[0]
        out += (float((np.hypot(q[..., 0] - o.x, q[..., 1] - o.y) - o.radius).min()),)
    return out


def test_paper_free_golden_numbers_come_from_the_reference_loop(brain_reference):
    """Where GOLDEN_FREE comes from: the independent reference loop gives it (paper-obstacle: slow suite)."""
    t_h, t_s, d_min = reference_goals(load_scenario("paper-free", seed=1), brain_reference)
    assert (t_h, t_s, round(d_min, 2)) == GOLDEN_FREE, f"reference loop, paper-free seed 1: {(t_h, t_s, d_min)}"


@pytest.mark.slow
def test_paper_obstacle_golden_numbers_come_from_the_reference_loop(brain_reference):
    t_h, t_s, d_min, clear = reference_goals(load_scenario("paper-obstacle", seed=1), brain_reference)
    got = (round(t_h, 1), round(t_s, 1), round(d_min, 2), round(clear, 2))
    assert got == GOLDEN_OBSTACLE, f"reference loop, paper-obstacle seed 1: {(t_h, t_s, d_min, clear)}"


def test_paper_studies_seed_1_reach_every_goal():
    """Seed 1 gives the golden numbers, which the per-robot reference loop gives too (tests above)."""
    free = load_scenario("paper-free", seed=1)
    g = sim.simulate(free).goals
    assert_goals(g, free, "paper-free seed 1")
    assert (g.t_heading_s, g.t_speed_s, round(g.d_min, 2)) == GOLDEN_FREE, f"paper-free seed 1: {g}"
    obst = load_scenario("paper-obstacle", seed=1)
    g = sim.simulate(obst).goals
    assert_goals(g, obst, "paper-obstacle seed 1")
    assert (round(g.t_heading_s, 1), round(g.t_speed_s, 1), round(g.d_min, 2), round(g.obstacle_clearance, 2)) == GOLDEN_OBSTACLE, f"{g}"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-free", "paper-obstacle"])
@pytest.mark.parametrize("seed", [2, 3, 4, 5, 6])
def test_paper_studies_reach_every_goal_for_several_seeds(name, seed):
    scn = load_scenario(name, seed=seed)
    assert_goals(sim.simulate(scn).goals, scn, f"{name} seed {seed}")


def test_random_start_violating_the_precondition_is_flagged(capsys):
    scn = load_scenario("random", robots=120, seed=0)
    scn = lasting(scn, 0.05)
    res = sim.simulate(scn)
    assert not res.precondition.ok and not res.goals.precondition_ok, f"V1(0) = {res.precondition.v1_0}"
    assert res.precondition.v1_0 >= scn.params.U_M
    err = capsys.readouterr().err
    assert "warning" in err and "V1(0)" in err, f"stderr: {err!r}"


@pytest.mark.slow
def test_ten_thousand_robots_run():
    scn = load_scenario("random", robots=10_000, seed=0)
    scn = lasting(scn, 0.2)
    res = sim.simulate(scn)
    assert res.goals.robots == 10_000 and res.goals.ticks == 20 and res.goals.collisions == 0
    assert res.goals.max_abs_u <= paper.flock_bounds(10_000, 0, 0.0, scn.params)[0], res.goals


# --------------------------------------------------------------------------- recording


def test_recording_has_every_channel_ticks_times_robots(tmp_path):
    scn = parse_scenario(EQ_TOML)
    scn = lasting(scn, 10.0)
    res, path = record(scn, tmp_path, run="rec-test")
    n, ticks = scn.robots, scn.ticks
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {c.topic: summary.statistics.channel_message_counts.get(c.id, 0) for c in summary.channels.values()}
    pre = "zflock/rec-test/"
    assert counts[pre + "robot/*/odom"] == ticks * n and counts[pre + "robot/*/cmd"] == ticks * n, f"counts {counts}"
    assert counts[pre + "world/graph"] == ticks and counts[pre + "world/status"] == 2, f"counts {counts}"
    chans = read_recording(path)
    odom = by_tick(chans["robot/*/odom"])
    beta = by_tick(chans["robot/*/beta"])
    sensing = sum(1 for k in odom for m in odom[k].values() if m.beta_count)
    assert counts[pre + "robot/*/beta"] == sensing > 0, "one beta message per sensing robot and tick"
    for k, robots in beta.items():
        for i, m in robots.items():
            assert len(m.agents) == odom[k][i].beta_count and [a.obstacle for a in m.agents] == sorted(a.obstacle for a in m.agents)
            assert all(a.distance < scn.params.sensing_range for a in m.agents)
    cmd = by_tick(chans["robot/*/cmd"])
    # Tick 0's commands used the tick-0 states: neighbour ticks 0, not -1.
    assert all(c.neighbour_ticks == [0] * len(c.neighbours) for c in cmd[0].values()), [c.neighbour_ticks for c in cmd[0].values()]
    for k in range(1, ticks):
        for i in range(n):
            c, o = cmd[k][i], odom[k][i]
            assert c.seq == k and c.neighbour_ticks == [k - 1] * len(c.neighbours) and c.neighbours == sorted(c.neighbours)
            prev = cmd[k - 1][i]
            # Odometry carries the command applied over the last step (after the limits) and its clip flags.
            assert o.u == max(-scn.limits.u_max, min(scn.limits.u_max, prev.u)), f"tick {k} robot {i}"
            assert o.u_clipped == (abs(prev.u) > scn.limits.u_max)
            assert o.tau == max(-scn.limits.tau_max, min(scn.limits.tau_max, prev.tau))
    graphs = {g.tick: g for g in chans["world/graph"]}
    for k in (0, 1, ticks // 2, ticks - 1):
        edges = sorted((c.id, j) for c in cmd[k].values() for j in c.neighbours)
        assert sorted(zip(graphs[k].src, graphs[k].dst)) == edges, f"tick {k}: graph != union of N_i"
    status = chans["world/status"]
    assert [s.state for s in status] == ["running", "done"] and status[0].ticks == ticks and status[1].tick == ticks
    assert odom[0][0].u == 0.0 and not odom[0][0].u_clipped, "nothing applied before the first tick"
    assert sum(m.u_clipped for k in odom for m in odom[k].values()) == res.goals.clips_u


# --------------------------------------------------------------------------- the command


def test_cli_json_has_every_goal_key(tmp_path):
    p = zflock("sim", "paper-obstacle", "--seed", "2", "--duration", "2", "--json", "--no-record", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)  # exactly one JSON object, nothing else on stdout
    missing = REQUIRED_JSON_KEYS - doc.keys()
    assert not missing, f"missing keys {missing} in {doc}"
    assert doc["robots"] == 15 and doc["ticks"] == 200 and doc["precondition"]["ok"] is True and doc["recording"] is None
    assert not (tmp_path / "runs").exists(), "--no-record writes nothing"


def test_cli_records_to_a_fresh_run_directory(tmp_path):
    p = zflock("sim", "paper-free", "--duration", "1", "--quiet", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    runs = list((tmp_path / "runs").glob("paper-free-sim-*/run.mcap"))
    assert len(runs) == 1 and str(runs[0].relative_to(tmp_path)) in p.stdout, p.stdout
    assert "heading converged" in p.stdout and "FAIL" in p.stdout, "1 s is too short to converge: FAIL marks expected"
    counts = {k: len(v) for k, v in read_recording(runs[0]).items()}
    assert counts["robot/*/odom"] == 100 * 15 and counts["robot/*/cmd"] == 100 * 15
    out = tmp_path / "mine"
    first = zflock("sim", "paper-free", "--duration", "0.5", "--out", str(out), "--json", cwd=tmp_path)
    again = zflock("sim", "paper-free", "--duration", "0.5", "--out", str(out), "--json", cwd=tmp_path)
    recs = [json.loads(p.stdout)["recording"] for p in (first, again)]
    assert all(r["mode"] == "sim" and r["scenario"] == "paper-free" for r in recs), recs
    paths = [Path(r["path"]) for r in recs]
    assert first.returncode == again.returncode == 0, first.stderr + again.stderr
    assert paths[0] != paths[1] and all(p.parent.parent == out and p.is_file() for p in paths), f"--out {out}: {paths}"


@pytest.mark.parametrize(
    "args, needle",
    [
        (["nope"], "no scenario 'nope'"),
        (["paper-free", "--robots", "0"], "--robots"),
        (["paper-free", "--duration", "-1"], "--duration"),
        (["paper-free", "--duration", "0.001"], "shorter than one tick"),
        (["paper-free", "--seed", "x"], "--seed"),
        (["paper-free", "--out", "d", "--no-record"], "not allowed"),
        (["bad.toml"], "$.params"),
        ([], "scenario"),
    ],
)
def test_cli_bad_arguments_exit_2_with_a_message(args, needle, tmp_path):
    (tmp_path / "bad.toml").write_text("[params]\nwhatever = 1\n")
    p = zflock("sim", *args, cwd=tmp_path)
    assert p.returncode == 2, f"{args}: rc {p.returncode}"
    assert needle in p.stderr and "Traceback" not in p.stderr, f"{args}: stderr {p.stderr!r}"


# --------------------------------------------------------------------------- the goal tracker, tick by tick
#
# The tracker's numbers are compared with the simulator's elsewhere, but both come from the same
# GoalTracker: a wrong definition would pass there. These feed it hand-made ticks whose goals are
# known by construction (each test names the mutants of world/goals.py it kills).

TRACK_TOML = """
name = "tracker"
seed = 1
[params]
theta_r = 0.5
theta_r_rate = 0.1
[timing]
dt = 0.1
duration = 1.0
[init]
layout = "explicit"
[[init.robot]]
x = 0.0
y = 0.0
[[init.robot]]
x = 4.0
y = 0.0
[[init.robot]]
x = 8.0
y = 0.0
"""


def _track(ticks, toml=TRACK_TOML, pre=None):
    """Feed a GoalTracker: ticks = [(state (x, y, theta, v, w) lists, u, tau, src, dst, kw)]; its Goals."""
    scn = parse_scenario(toml)
    tracker = GoalTracker(scn, pre or check_precondition(scn, initial_state(scn)))
    for k, (st, u, tau, src, dst, kw) in enumerate(ticks):
        state = State(*(np.array(a, dtype=float) for a in st))
        tracker.update(k, round(k * scn.timing.dt * 1e9), state, np.array(u, float), np.array(tau, float),
                       np.array(src, np.int64), np.array(dst, np.int64), **kw)
    return tracker.result()


def _line(k, theta_off=(0.0, 0.0, 0.0), v=(1.0, 1.0, 1.0), x=(0.0, 4.0, 8.0)):
    """Three robots on a line, headings theta_r(t_k) + theta_off."""
    ref = 0.5 + 0.1 * k * 0.1
    return [list(x), [0.0] * 3, [ref + o for o in theta_off], list(v), [0.0] * 3]


CHAIN = ([0, 1, 1, 2], [1, 0, 2, 1])  # src, dst: 0 - 1 - 2


def test_tracker_convergence_times_are_after_the_last_violation():
    """A heading 0.02 off until tick 4 (and 2 pi off, i.e. aligned, always); speeds 0.5 apart until
    tick 6: t_heading = 0.5 s, t_speed = 0.7 s. Mutants killed: theta_r without its rate, no wrap,
    >= tol read as >, the time of the violating tick instead of the next, max - min as max + min."""
    ticks = []
    for k in range(10):
        off = (2 * math.pi, 0.02 if k <= 4 else 0.0099, -0.0099)
        v = (1.0, 1.5 if k <= 6 else 1.0 + 0.0099, 1.0)
        ticks.append((_line(k, off, v), [0.0] * 3, [0.0] * 3, *CHAIN, {}))
    g = _track(ticks)
    assert (g.t_heading_s, g.t_speed_s) == (0.5, 0.7), f"{g.t_heading_s}, {g.t_speed_s}"
    exact = [(_line(k, (0.0, 0.01 if k == 2 else 0.0, 0.0), (0.0, 0.01 if k == 3 else 0.0, 0.0)), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(10)]
    g = _track(exact)
    assert (g.t_heading_s, g.t_speed_s) == (0.3, 0.4), f"exactly at the tolerance is a violation: {g.t_heading_s}, {g.t_speed_s}"
    assert (g.max_abs_u, g.max_abs_tau, g.clips_u, g.clips_tau) == (0.0, 0.0, 0, 0), "no command, nothing clipped (nothing passed)"
    just_in = _track([(_line(k, (0.0, 0.0099995, 0.0)), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(3)])
    assert just_in.t_heading_s == 0.0, "0.0099995 rad off is within the tolerance (decided exactly near it)"
    one = parse_scenario(TRACK_TOML.split("[[init.robot]]")[0] + "[[init.robot]]\nx = 0.0\ny = 0.0\n")
    off = _track([([[0.0], [0.0], [0.5 + 0.01 * k + 0.3], [1.0], [0.0]], [0.0], [0.0], [], [], {}) for k in range(3)], toml=to_toml(one))
    assert off.t_heading_s is None and off.bound_u == 0.0, f"a single robot 0.3 rad off never converges; with no neighbour its bound is 0: {off}"
    still = [(_line(k, (0.0, 0.0, 0.5 if k == 9 else 0.0), (1.0, 1.0, 2.0 if k == 9 else 1.0)), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(10)]
    g = _track(still)
    assert (g.t_heading_s, g.t_speed_s) == (None, None), f"violated at the last tick: never converged, got {g.t_heading_s}, {g.t_speed_s}"
    always = _track([(_line(k), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(10)])
    assert (always.t_heading_s, always.t_speed_s) == (0.0, 0.0), f"{always.t_heading_s}, {always.t_speed_s}"
    huge = _track([(_line(k, (4e6 * math.pi, 0.0, 0.0)), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(3)])
    assert huge.t_heading_s == 0.0, f"theta = theta_r + 2e6 (2 pi) is aligned: {huge.t_heading_s}"
    huge_off = _track([(_line(k, (4e6 * math.pi + 0.3, 0.0, 0.0)), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(3)])
    assert huge_off.t_heading_s is None, f"theta = theta_r + 2e6 (2 pi) + 0.3 is off: {huge_off.t_heading_s}"


def test_tracker_distances_collisions_commands_clips_and_size():
    """d_min over every pair and tick, collisions = ticks below r0, the largest |u| and |tau| of
    either sign, clip counts summed, robots/ticks/duration. Mutants killed: min -> max, < r0 ->
    <= r0, abs dropped, += -> =, duration without the last step."""
    ticks = []
    for k in range(5):
        x = (0.0, 4.0 - (3.5 if k == 2 else 0.0) - (3.0 if k == 3 else 0.0) - (3.2 if k == 4 else 0.0), 8.0)  # 0.5, 1.0 (= r0), 0.8 from robot 0
        u = [0.1, -0.7 if k == 1 else 0.2, 0.3]
        tau = [0.0, 0.0, -1.25 if k == 4 else 0.5]
        ticks.append((_line(k, x=x), u, tau, *CHAIN, dict(clipped_u=k, clipped_tau=1)))
    g = _track(ticks)
    assert g.d_min == 0.5 and g.collisions == 2, f"d_min {g.d_min}, collisions {g.collisions} (r0 = 1: ticks 2 and 4 are closer)"
    assert g.precondition_ok is True and g.v1max == check_precondition(parse_scenario(TRACK_TOML), initial_state(parse_scenario(TRACK_TOML))).v1max, g
    assert (g.max_abs_u, g.max_abs_tau) == (0.7, 1.25), (g.max_abs_u, g.max_abs_tau)
    assert (g.clips_u, g.clips_tau) == (0 + 1 + 2 + 3 + 4, 5), (g.clips_u, g.clips_tau)
    assert (g.robots, g.ticks, g.duration_s) == (3, 5, 0.5), (g.robots, g.ticks, g.duration_s)
    hinted = _track([(st, u, tau, s, d, dict(kw, d_min=9.0)) for st, u, tau, s, d, kw in ticks])
    assert hinted.d_min == 9.0, f"a caller's exact d_min is used: {hinted.d_min}"


def test_tracker_connectivity_from_tick_one():
    """Tick 0's empty graph is not a disconnection; losing the edge 1 - 2 at tick 3 is, with or
    without a hint; a hint 'nothing removed' keeps the verdict. Mutants killed: tick >= 1 -> > 1 or
    >= 0, the first graph not checked, setdiff1d direction, graph_ok not updated."""
    def run(edges_by_tick, **kw):
        return _track([(_line(k), [0.0] * 3, [0.0] * 3, *e, kw) for k, e in enumerate(edges_by_tick)]).connected

    empty = ([], [])
    broken = ([0, 1], [1, 0])
    assert run([empty, CHAIN, CHAIN, CHAIN]), "tick 0 has no edges by construction"
    assert not run([empty, CHAIN, CHAIN, broken, CHAIN]), "edge 1 - 2 lost at tick 3"
    assert not run([empty, broken, CHAIN]), "the first graph (tick 1) is checked"
    assert not run([empty, CHAIN, broken], edges_removed=True), "hint: removed -> checked"
    assert not run([empty, broken, CHAIN], edges_removed=False), "the first graph is checked even when the caller says nothing was removed"
    assert run([empty, CHAIN, broken], edges_removed=False), "later, the caller's word is taken (its hint is exact in zflock sim)"
    assert run([empty, CHAIN, ([0, 1, 2], [1, 2, 0])]), "one direction per pair is enough: the graph is taken undirected"
    apart = parse_scenario(TRACK_TOML.replace("x = 8.0", "x = 80.0"))
    pre = check_precondition(apart, initial_state(apart))
    assert not pre.connected and not _track([(_line(k), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(3)], pre=pre).connected, "G(0) disconnected"


def test_tracker_bounds_and_obstacle_clearance():
    """bound_u = (N - 1 + obstacles)(max|phi| + M1), bound_tau = max|theta_r''| + M2 + 2 pi k_theta with
    the largest |beta theta''| fed (tests/helpers/paper.py); clearance = min distance to a surface,
    contacts = ticks at or inside one. Mutants killed: N - 1 -> N, obstacles not counted, abs of
    theta'' dropped, clearance not minimised, c <= 0 -> c < 0."""
    toml = TRACK_TOML + "[[obstacles]]\nx = 0.0\ny = 3.0\nradius = 1.0\n[[obstacles]]\nx = 50.0\ny = 50.0\nradius = 1.0\n"
    ticks = []
    for k in range(5):
        st = _line(k)
        st[1] = [{0: 0.0, 1: 0.0, 2: 1.5, 3: 2.0, 4: 2.5}[k], 0.0, 0.0]  # robot 0 at (0, y): 2, 2, 0.5, 0 (on the surface), -0.5 (inside)
        ddot = np.array([0.5, -3.0 if k == 1 else 0.1])
        ticks.append((st, [0.0] * 3, [0.0] * 3, *CHAIN, dict(beta_theta_ddot=ddot)))
    g = _track(ticks, toml=toml)
    p = parse_scenario(toml).params
    want_u, want_tau = paper.flock_bounds(3, 2, 3.0, p)
    assert g.bound_u == pytest.approx(want_u, rel=1e-12) and g.bound_tau == pytest.approx(want_tau, rel=1e-12), (g.bound_u, g.bound_tau, want_u, want_tau)
    assert g.obstacle_clearance == -0.5 and g.obstacle_contacts == 2, (g.obstacle_clearance, g.obstacle_contacts)
    free = _track(ticks[:2], toml=toml)
    assert free.obstacle_clearance == pytest.approx(2.0) and free.obstacle_contacts == 0, free.obstacle_clearance
    none = _track([(_line(k), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(2)])
    assert none.obstacle_clearance is None and none.bound_tau == pytest.approx(paper.flock_bounds(3, 0, 0.0, p)[1], rel=1e-12), none


def test_tracker_precondition_values_and_warnings():
    """V1(0) = 1/2 sum_i sum_j U(r_ij) + 1/2 sum v_i^2 (U from the paper's bump, integrated here
    independently), edges of rule 1, and the three warnings. Mutants killed: one direction of each
    edge only, 1/2 dropped, the V1max form tested when U(R0 - eps2) = 0, warnings not raised."""
    scn = parse_scenario(TRACK_TOML.replace("[init]", "[init]").replace("x = 8.0", "x = 5.5"))  # robot 2 at 1.5 from robot 1: U > 0
    st = initial_state(scn)
    pre = check_precondition(scn, st)
    p = scn.params
    s = np.linspace(p.r0, p.a, 200_001)[1:-1]
    p1 = paper.bump_peaks(p)[0]
    h1, s0 = (p.a - p.r0) / 2, (p.a + p.r0) / 2

    def u_of(r):  # U(r) = U_M + integral_{r0}^{r} phi on the repulsive branch (r in (r0, a))
        ss = s[s <= r]
        return p.U_M + np.trapezoid(p1 * np.exp(-((ss - s0) ** 2) / (h1**2 - (ss - s0) ** 2)), ss)

    pairs = [(0, 1, 4.0), (1, 2, 1.5), (0, 2, 5.5)]  # 4.0 and 5.5 are in the dead zone [a, A] = [3, 6]: U = 0
    want = 0.5 * 2 * sum(u_of(r) if r < p.a else 0.0 for _i, _j, r in pairs) + 0.5 * float(np.dot(st.v, st.v))
    assert pre.edges == 3 and pre.connected and pre.v1_0 == pytest.approx(want, rel=1e-6), (pre.edges, pre.v1_0, want)
    assert pre.ok == (want < p.U_M) and not pre.warnings, pre.warnings
    moving = parse_scenario(TRACK_TOML.replace("x = 0.0\ny = 0.0", "x = 0.0\ny = 0.0\nv = 5.0").replace("x = 4.0\ny = 0.0", "x = 4.0\ny = 0.0\nv = 2.0")
                            .replace("x = 8.0\ny = 0.0", "x = 8.0\ny = 0.0\nv = 1.0"))  # dead-zone pairs: V1(0) = (25 + 4 + 1) / 2 = U_M exactly
    pre = check_precondition(moving, initial_state(moving))
    assert pre.v1_0 == 15.0 and pre.v1max == 15.0 and not pre.ok and pre.U_M == 15.0, f"V1(0) = U_M is outside the basin (V1(0) < U_M needed): {pre}"
    assert pre.warnings == ["V1(0) = 15.000 >= U_M = 15.0: outside the basin where collision avoidance and connectivity are guaranteed"], pre.warnings
    apart = parse_scenario(TRACK_TOML.replace("x = 8.0", "x = 80.0"))
    pre = check_precondition(apart, initial_state(apart))
    assert not pre.ok and pre.warnings == ["G(0) is not connected: the theorem's cohesion guarantee does not apply"], pre
    strict = parse_scenario(TRACK_TOML.replace("theta_r = 0.5", "theta_r = 0.5\neps2 = 1.0"))  # U(R0 - eps2) = U(7) > 0: the paper's V1max form
    pre = check_precondition(strict, initial_state(strict))
    v0 = initial_state(strict).v
    assert pre.v1max == pytest.approx(0.5 * float(v0 @ v0) + 3 * control.coordination(np.array([7.0]), strict.params)[0]), pre.v1max
    assert pre.v1max >= strict.params.U_M and [w for w in pre.warnings if "V1max" in w] == [f"paper's V1max = {pre.v1max:.3f} >= U_M = 15.0"], pre.warnings
    assert not any("eq. V10" in w for w in pre.warnings), f"V1(0) = {pre.v1_0} is below V1max - U(7): {pre.warnings}"


def test_goals_table_marks_fails():
    g = _track([(_line(k, (0.0, 0.5, 0.0)), [0.0] * 3, [0.0] * 3, *CHAIN, {}) for k in range(3)])
    table = goals_table(g, "t")
    lines = {line.split(None, 1)[1].split("  ")[0]: line.split()[0] for line in table.splitlines()[1:]}
    assert lines["heading converged (s)"] == "FAIL" and lines["speed converged (s)"] == "ok" and lines["graph connected"] == "ok", table
    assert table.splitlines()[0] == "t: 3 robots, 3 ticks, 0.3 s" and "never" in table and "obstacle" not in table, table
    toml = TRACK_TOML + "[[obstacles]]\nx = 0.0\ny = 30.0\nradius = 1.0\n"
    g = _track([(_line(k), [0.25, -0.5, 0.0], [0.0, 0.125, 0.0], *CHAIN, {}) for k in range(3)], toml=toml)
    p = parse_scenario(toml).params
    bu, bt = paper.flock_bounds(3, 1, 0.0, p)
    assert goals_table(g, "run") == "\n".join([
        "run: 3 robots, 3 ticks, 0.3 s",
        "  ok   heading converged (s)     0.00",
        "  ok   speed converged (s)       0.00",
        "  ok   min distance              4.000",
        "  ok   graph connected           True",
        f"  ok   max |u| / bound           0.500 / {bu:.3f}",
        f"  ok   max |tau| / bound         0.125 / {bt:.3f}",
        "  ok   obstacle clearance        29.000",
        f"  ok   precondition V1(0) < U_M  True (V1(0) = {g.v1_0:.3f})",
    ]), goals_table(g, "run")


def test_zflock_scenarios_lists_the_builtins_and_prints_one_in_full(tmp_path):
    """``zflock scenarios``: one line per built-in with its size and length; ``zflock scenarios NAME``
    prints TOML that loads back to exactly the built-in (every default filled in, so it is a
    template). Mutants killed: a built-in left out, the defaults not written, the wrong scenario printed."""
    from zflock.config import builtin_names

    listing = zflock("scenarios", cwd=tmp_path)
    assert listing.returncode == 0, listing.stderr
    rows = {line.split()[0]: line.split()[1:5] for line in listing.stdout.splitlines()}
    assert set(rows) == set(builtin_names()) >= {"paper-free", "paper-obstacle", "random"}, listing.stdout
    for name in builtin_names():
        scn = load_scenario(name)
        assert rows[name][:4] == [str(scn.robots), "robots", f"{scn.timing.duration:g}", "s"], f"{name}: {rows[name]}"
        shown = zflock("scenarios", name, cwd=tmp_path)
        assert shown.returncode == 0, shown.stderr
        back = tmp_path / f"{name}.toml"
        back.write_text(shown.stdout)
        assert load_scenario(back) == scn, f"zflock scenarios {name} does not load back to {name}"
        assert "[params]" in shown.stdout and "[runtime]" in shown.stdout and "stale_after" in shown.stdout, f"{name}: defaults missing"
    bad = zflock("scenarios", "nope", cwd=tmp_path)
    assert bad.returncode == 2 and "no scenario 'nope'" in bad.stderr and "Traceback" not in bad.stderr, bad.stderr


@pytest.mark.parametrize(
    "change, warning",
    [
        (("x = 8.0", "x = 80.0"), "G(0) is not connected"),
        (("x = 8.0", "x = 5.05"), "V1(0) = "),  # U(1.05) ~ U_M: outside the basin
        (("theta_r = 0.5", "theta_r = 0.5\neps2 = 1.0"), "paper's V1max = "),  # U(R0 - eps2) > 0: the paper's stricter form
    ],
    ids=["disconnected", "V1(0) >= U_M", "V1max"],
)
def test_zflock_sim_warns_about_a_start_outside_the_theorem(tmp_path, change, warning):
    """The start conditions are checked before the run and reported on stderr (the run still runs,
    exit 0); a start inside them gives no warning. Mutant killed: warnings collected but not printed."""
    bad = tmp_path / "bad.toml"
    good = tmp_path / "good.toml"
    bad.write_text(TRACK_TOML.replace(*change).replace("x = 0.0\ny = 0.0", "x = 0.0\ny = 0.0\nv = 1.0" if "5.05" in change[1] else "x = 0.0\ny = 0.0"))
    good.write_text(TRACK_TOML)
    p = zflock("sim", str(bad), "--no-record", "--json", cwd=tmp_path)
    assert p.returncode == 0 and f"zflock sim: warning: {warning}" in p.stderr, f"{change}: rc {p.returncode}, stderr {p.stderr!r}"
    assert json.loads(p.stdout)["precondition"]["ok"] is False, p.stdout
    q = zflock("sim", str(good), "--no-record", "--json", cwd=tmp_path)
    assert q.returncode == 0 and "warning" not in q.stderr and json.loads(q.stdout)["precondition"]["ok"] is True, q.stderr


def test_bench_sim_prints_its_table_in_a_tiny_mode(monkeypatch, capsys):
    """python -m zflock.tools.bench.sim with tiny runs: a header, one row per case, the numbers of
    the runs it made (robots, ticks, messages written). Not its speed."""
    from zflock.tools.bench import sim as bench

    monkeypatch.setattr(bench, "RANDOM_RUNS", ((12, 30),))
    monkeypatch.setattr(bench, "RECORDED_TICKS", 20)
    assert bench.main() == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("zflock sim benchmark:") and lines[1].split()[:3] == ["case", "robots", "ticks"] and set(lines[2]) == {"-"}, lines[:3]
    rows = lines[3:]
    assert [r[:28].strip() for r in rows] == ["random, no recording", "paper-free, no recording", "paper-free, recording"], rows
    cells = [r[28:].split() for r in rows]
    assert [c[:2] for c in cells] == [["12", "30"], ["15", "20"], ["15", "20"]], cells
    assert all(c[7] in ("ok", "violated") and float(c[2]) >= 0 for c in cells), cells
    msgs = int(cells[2][8].replace(",", ""))
    assert msgs >= 20 * 15 * 2 + 20, f"a 20-tick recording of 15 robots holds odom + cmd per robot-tick and a graph per tick: {msgs}"
