"""The vectorised simulator: equal to N Brains, exact Verlet lists and goal hints, the paper's goals,
its recording, and the ``zflock sim`` command."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from zflock import protocol
from zflock.config import load_scenario, parse_scenario
from zflock.errors import ScenarioError
from zflock.layouts import State, initial_state
from zflock.recording import Recorder, RunInfo
from zflock.world import sim
from zflock.world.goals import GoalTracker, check_precondition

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


def read_recording(path: Path) -> dict[str, list[protocol.Message]]:
    """Every message of every channel, decoded, with the plain mcap reader (channel -> messages in order)."""
    dec = protocol.decoder()
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            leaf = channel.topic.split("/", 2)[2]  # drop zflock/<run>/
            if leaf.startswith("viz/"):
                continue
            out[leaf].append(dec.decode(message.data))
    return out


def record(scn, tmp_path: Path, run: str = "t", **kw) -> tuple[sim.SimResult, Path]:
    path = tmp_path / f"{run}.mcap"
    with Recorder(path, RunInfo.for_scenario(scn, run, "sim")) as rec:
        res = sim.simulate(scn, recorder=rec, run=run, **kw)
    return res, path


def lasting(scn, seconds: float, **timing):
    """``scn`` with another duration (and optionally dt)."""
    return msgspec.structs.replace(scn, timing=msgspec.structs.replace(scn.timing, duration=seconds, **timing))


def by_tick(msgs):
    table: dict[int, dict[int, protocol.Message]] = defaultdict(dict)
    for m in msgs:
        table[m.tick][m.id] = m
    return table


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


def test_first_tick_has_no_edges_and_rule_one_starts_the_graph():
    scn = load_scenario("paper-free", seed=1)
    st0 = initial_state(scn)
    graphs = sim._Graphs(scn.robots, scn.params, sim.SKIN)
    src, dst, _, _ = graphs.step(st0, None)
    assert src.size == 0 and not graphs.started.any(), "at k = 0 nobody has heard from anybody"
    src, dst, _, _ = graphs.step(st0, st0)
    d = np.hypot(st0.x[src] - st0.x[dst], st0.y[src] - st0.y[dst])
    p = scn.params
    assert np.all((d > p.eps1) & (d < p.R - p.eps2)), "tick 1 uses rule 1"
    assert graphs.started.all()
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
    assert g.max_abs_u <= g.bound_u and g.max_abs_tau <= g.bound_tau, f"{label}: commands beyond the bounds {g}"
    assert g.t_heading_s is not None and g.t_heading_s < 0.9 * end, f"{label}: headings not converged ({g.t_heading_s})"
    assert g.t_speed_s is not None and g.t_speed_s < 0.9 * end, f"{label}: speeds not converged ({g.t_speed_s})"
    if scn.obstacles:
        assert g.obstacle_contacts == 0 and g.obstacle_clearance > 0, f"{label}: obstacle clearance {g.obstacle_clearance}"


def test_paper_studies_seed_1_reach_every_goal():
    """Seed 1 against the independent per-robot reference loop's numbers (see the task notes)."""
    free = load_scenario("paper-free", seed=1)
    g = sim.simulate(free).goals
    assert_goals(g, free, "paper-free seed 1")
    assert (g.t_heading_s, g.t_speed_s, round(g.d_min, 2)) == (13.37, 10.71, 2.66), f"paper-free seed 1: {g}"
    obst = load_scenario("paper-obstacle", seed=1)
    g = sim.simulate(obst).goals
    assert_goals(g, obst, "paper-obstacle seed 1")
    assert (round(g.t_heading_s, 1), round(g.t_speed_s, 1), round(g.d_min, 2), round(g.obstacle_clearance, 2)) == (99.6, 121.5, 2.60, 0.28), f"{g}"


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
    assert res.goals.max_abs_u <= res.goals.bound_u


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


def zflock(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zflock.tools.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=120)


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
