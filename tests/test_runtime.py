"""The distributed runtime end to end: real router, recorder, world and robot processes on loopback.

- lockstep runs equal ``world.sim.simulate`` within 1e-9 on positions at every tick, and each other;
- realtime runs meet the flocking goals (full length: slow; a short smoke by default);
- range limiting: robots receive only the states of robots in the cells around them;
- a robot killed mid-run is noticed within a second, the rest go on, a restarted one rejoins;
  Ctrl-C to ``zflock run`` leaves no process behind and a finished MCAP.
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from helpers import (
    CLI,
    alive,
    children_of,
    client_conf,
    cmdline,
    nice_of,
    paper,
    processes_mentioning,
    stop_all,
    until,
    with_runtime,
    write_scenario,
)

from zflock import keys, protocol
from zflock.agent.inbox import RealtimeInbox
from zflock.agent.node import Robot
from zflock.config import (
    ExplicitLayout,
    LawParams,
    RobotStart,
    Scenario,
    load_scenario,
)
from zflock.layouts import initial_neighbours_of, initial_state
from zflock.nodes import spec
from zflock.nodes.runner import Drops, Node, StopSignals
from zflock.recording import open_recording
from zflock.recording.parts import RunRecording
from zflock.tools.analyze import analyze
from zflock.tools.launcher import ROBOT_NICE
from zflock.tools.supervise import MAX_RESTARTS
from zflock.world.realtime import odometry_every
from zflock.world.sim import simulate

# --------------------------------------------------------------------------- run helpers (test_faults uses them too)


def zflock_run(scenario: str | Path, out: Path, *extra: str, timeout_s: float = 300) -> tuple[dict, Path]:
    """``zflock run SCENARIO --out OUT --json ...``: (its JSON, the run folder)."""
    r = subprocess.run([*CLI, "run", str(scenario), "--out", str(out), "--json", *extra], capture_output=True, text=True, timeout=timeout_s)
    folders = sorted(out.iterdir()) if out.exists() else []
    assert r.returncode == 0, f"zflock run {scenario} {extra}: rc={r.returncode}\nstderr:\n{r.stderr[-3000:]}\n{_logs_tail(folders)}"
    assert len(folders) == 1, f"expected one fresh run folder under {out}, found {folders}"
    return json.loads(r.stdout), folders[0]


def _logs_tail(folders: list[Path]) -> str:
    out = []
    for f in folders:
        for log in sorted((f / "logs").glob("*.log")):
            lines = log.read_text(errors="replace").splitlines()
            bad = [x for x in lines if "Traceback" in x or "ERROR" in x or "WARNING" in x]
            if bad:
                out.append(f"{log.name}: " + " | ".join(bad[-3:]))
    return "\n".join(out)


def trajectory(mcap: Path) -> np.ndarray:
    """(K, N, 5) x, y, theta, v, w per odometry tick (NaN where missing; the last odometry of a tick wins)."""
    rec = open_recording(mcap)  # a run folder: all its parts, the last of them finished
    last = rec.parts[-1] if isinstance(rec, RunRecording) else rec
    assert not last.truncated, last.note
    scn_ticks, n = None, rec.info.robots
    odoms = [m for _t, m in rec.decoded([keys.channel(keys.odom(rec.info.run, 0))])]
    scn_ticks = max(m.tick for m in odoms) + 1
    traj = np.full((scn_ticks, n, 5), np.nan)
    for m in odoms:
        traj[m.tick, m.id] = (m.x, m.y, m.theta, m.v, m.w)
    return traj


def messages(mcap: Path, leaf_key: str) -> list:
    rec = open_recording(mcap)
    return [m for _t, m in rec.decoded([keys.channel(leaf_key.replace("RUN", rec.info.run))])]


def goals_failed(g: dict, params: LawParams | None = None) -> list[str]:
    """The flocking goals a run's JSON does not meet; the command bounds are the paper's, derived
    in tests/helpers/paper.py for ``params`` (default: the paper's), not the ones the run reports."""
    bad = []
    p = params or LawParams()
    obstacles = 0 if g["obstacle_clearance"] is None else 1  # the studies have at most one obstacle
    bound_u, bound_tau = paper.flock_bounds(g["robots"], obstacles, 0.0, p)
    if not (g["bound_u"] == pytest.approx(bound_u, rel=1e-9) and g["bound_tau"] >= bound_tau * (1 - 1e-12)):
        bad.append(f"bounds {g['bound_u']}, {g['bound_tau']} are not the paper's {bound_u}, {bound_tau}")
    if g["t_heading_s"] is None:
        bad.append("heading never converged")
    if g["t_speed_s"] is None:
        bad.append("speed never converged")
    if g["collisions"]:
        bad.append(f"{g['collisions']} ticks with a collision (d_min {g['d_min']:.3f})")
    if not g["connected"]:
        bad.append("graph not connected")
    if g["max_abs_u"] > bound_u or g["max_abs_tau"] > g["bound_tau"]:
        bad.append("a command above its bound")
    if g["obstacle_clearance"] is not None and g["obstacle_contacts"]:
        bad.append("obstacle contact")
    return bad


def name_of(pid: int) -> str:
    """A zflock node process by its subcommand ("world", "router", ...); a robot as "agent <id>"."""
    argv = cmdline(pid)
    sub = argv[3] if len(argv) > 3 else ""
    return f"agent {argv[argv.index('--id') + 1]}" if sub == "agent" and "--id" in argv else sub


# --------------------------------------------------------------------------- lockstep = sim


def check_equals_sim(scn: Scenario, runs: list[Path], label: str) -> None:
    ref = simulate(scn, keep_trajectory=True).trajectory
    trajs = [trajectory(f if (f / "run.part2.mcap").exists() else f / "run.mcap") for f in runs]
    for f, t in zip(runs, trajs):
        assert t.shape == ref.shape, f"{label} {f.name}: odometry for {t.shape} (ticks, robots), sim {ref.shape}"
        assert not np.isnan(t).any(), f"{label} {f.name}: odometry missing at ticks {np.unique(np.argwhere(np.isnan(t))[:, 0])[:10]}"
        err = np.abs(t[..., :2] - ref[..., :2]).max(axis=(1, 2))
        worst = int(err.argmax())
        assert err.max() <= 1e-9, f"{label} seed={scn.seed}: position differs from zflock sim by {err.max():.3g} m at tick {worst}"
    for t in trajs[1:]:
        assert np.array_equal(t, trajs[0]), f"{label}: two lockstep runs differ (max {np.nanmax(np.abs(t - trajs[0])):.3g})"


def test_lockstep_paper_free_equals_sim_and_repeats(tmp_path):
    scn = load_scenario("paper-free")
    path = write_scenario(tmp_path / "free.toml", scn, duration=2.0)
    short = load_scenario(path)
    runs = [zflock_run(path, tmp_path / f"out{i}")[1] for i in range(2)]
    check_equals_sim(short, runs, "paper-free 2 s")
    # The paper's start: each robot's tick-0 command used the tick-0 states of its G(0) neighbours.
    st0 = initial_state(short)
    first = sorted((m.id, m.neighbours, m.neighbour_ticks) for m in messages(runs[0] / "run.mcap", keys.cmd("RUN", 0)) if m.tick == 0)
    want = [(i, sorted(initial_neighbours_of(short, st0, i)), [0] * len(initial_neighbours_of(short, st0, i))) for i in range(short.robots)]
    assert first == want, f"tick-0 commands (id, neighbours, their ticks): {first[:3]}..., G(0) gives {want[:3]}..."


def test_lockstep_paper_obstacle_equals_sim(tmp_path):
    scn = load_scenario("paper-obstacle")
    path = write_scenario(tmp_path / "obs.toml", scn, duration=2.0)
    _g, run = zflock_run(path, tmp_path / "out")
    betas = messages(run / "run.mcap", keys.beta("RUN", 0))
    assert betas, "on the paper's start robots 12 and 13 sense the obstacle: beta messages expected"
    check_equals_sim(load_scenario(path), [run], "paper-obstacle 2 s")


def test_a_robot_joins_from_another_machine_with_no_scenario_file(tmp_path):
    """``zflock run --local-robots 14`` starts 0..13; robot 14 joins as the printed command says,
    from another working directory with no scenario file (it asks the world over Zenoh); the
    run completes and equals ``zflock sim``."""
    path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free"), duration=2.0)
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    elsewhere.mkdir()
    err_path = tmp_path / "launcher.err"
    with open(err_path, "wb") as err:
        launcher = subprocess.Popen([*CLI, "run", str(path), "--local-robots", "14", "--out", str(out), "--json"], stdout=subprocess.PIPE, stderr=err)
    robot = None
    try:
        hint = until(lambda: re.search(r"zflock agent --id I --run (\S+) -e (\S+)", err_path.read_text()), 60, "the launcher's join command")
        env = {k: v for k, v in os.environ.items() if k != "ZENOH_CONFIG"}
        robot = subprocess.Popen(
            [*CLI, "agent", "--id", "14", "--run", hint.group(1), "-e", hint.group(2)],
            cwd=elsewhere, env=env, stdout=open(tmp_path / "robot14.log", "wb"), stderr=subprocess.STDOUT,
        )
        stdout, _ = launcher.communicate(timeout=240)
        assert launcher.returncode == 0, f"zflock run --local-robots 14: rc {launcher.returncode}\n{err_path.read_text()[-3000:]}"
        assert robot.wait(timeout=30) == 0, f"robot 14: rc {robot.returncode}\n{(tmp_path / 'robot14.log').read_text()[-2000:]}"
    finally:
        stop_all(launcher, robot)
    assert not any(elsewhere.iterdir()), f"the remote robot left files: {list(elsewhere.iterdir())}"
    assert json.loads(stdout)["robots"] == 15
    check_equals_sim(load_scenario(path), [next(out.iterdir())], "paper-free 2 s, robot 14 joined remotely")


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("name", ["paper-free", "paper-obstacle"])
def test_lockstep_full_length_equals_sim_and_meets_goals(tmp_path, name):
    scn = load_scenario(name)
    g, run = zflock_run(name, tmp_path / "out", timeout_s=3600)
    check_equals_sim(scn, [run], f"{name} full length")
    assert not goals_failed(g), f"{name} lockstep: {goals_failed(g)}"


# --------------------------------------------------------------------------- realtime


def test_realtime_smoke(tmp_path):
    path = write_scenario(tmp_path / "rt.toml", load_scenario("paper-free"), duration=3.0, mode="realtime")
    g, run = zflock_run(path, tmp_path / "out")
    cmds = messages(run / "run.mcap", keys.cmd("RUN", 0))
    per_robot = np.bincount([c.id for c in cmds], minlength=15)
    expected = 3.0 * 50  # control_hz x duration
    assert per_robot.min() >= 0.5 * expected, f"realtime 3 s: commands per robot {per_robot.tolist()}, expected ~{expected:g}"
    with_nb = sum(1 for c in cmds if c.neighbours)
    assert with_nb >= 0.9 * len(cmds), f"only {with_nb} of {len(cmds)} realtime commands used any neighbour"
    assert g["recording"]["status"]["state"] == "done", g["recording"]["status"]
    assert g["recording"]["commands_missing"] == 0, f"a 15-robot realtime run lost commands: {g['recording']}"
    assert g["d_min"] > 1.0, f"d_min {g['d_min']}"
    # Odometry at the control rate (world.realtime.odometry_every): world_hz 100 / control_hz 50,
    # so robot 0's odometry ticks are the even ones (the warm-up repeats tick 0; realtime DROPs, so
    # a lost one may leave a gap of 4).
    rt = load_scenario(path).runtime
    every = odometry_every(rt.world_hz, rt.control_hz)
    ticks = sorted({m.tick for m in messages(run / "run.mcap", keys.odom("RUN", 0))})
    steps = set(np.diff(ticks).tolist())
    assert every == 2 and min(steps) == 2 and all(d % 2 == 0 for d in steps), (
        f"world_hz {rt.world_hz}, control_hz {rt.control_hz}: every {every}, odometry tick steps {steps}")
    assert len(ticks) >= 0.9 * 3.0 * rt.control_hz, f"{len(ticks)} odometry ticks in 3 s at {rt.control_hz:g} Hz"


def test_odometry_every_keeps_the_odometry_rate_at_or_above_the_control_rate():
    for world_hz, control_hz, every in ((100, 50, 2), (100, 20, 5), (100, 30, 3), (100, 60, 1), (100, 100, 1), (50, 100, 1), (1000, 50, 20)):
        got = odometry_every(world_hz, control_hz)
        assert got == every and world_hz / got >= min(control_hz, world_hz), f"world_hz {world_hz}, control_hz {control_hz}: every {got}, want {every}"


@pytest.mark.slow
@pytest.mark.timeout(1200)
@pytest.mark.parametrize("name", ["paper-free", "paper-obstacle"])
def test_realtime_full_length_meets_goals(tmp_path, name):
    # The obstacle study converges its speeds late (~121 s of 200) and a late disturbance undoes
    # that; 15 robots at 50 Hz are beyond this machine's realtime capacity today (BENCHMARKS.md,
    # issue 11: 20-25 zflock robots meet 99 % of deadlines), so it runs at half speed (time_scale 0.5:
    # the same realtime semantics, own clocks and stale states, with CPU to spare).
    scenario = name if name == "paper-free" else write_scenario(tmp_path / f"{name}.toml", load_scenario(name), time_scale=0.5)
    g, _run = zflock_run(scenario, tmp_path / "out", "--mode", "realtime", timeout_s=3600)
    assert not goals_failed(g), f"{name} realtime: {goals_failed(g)}"


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_realtime_oversubscribed_machine_keeps_the_worlds_link(tmp_path):
    """50 robot processes at 50 Hz oversubscribe 2 cores. With BLOCK congestion control a starved
    robot stalled the router's reading of the world's link until Zenoh closed it after 5 s: the
    world 'lost' every robot mid-run and the robots quit. Realtime traffic DROPs, so the world
    keeps its link and runs every tick. (What an overloaded run still gets wrong -- seconds of
    backlog towards starved robots, a 'done' arriving late or not at all -- is not asserted.)"""
    path = write_scenario(tmp_path / "rt50.toml", load_scenario("random", robots=50), duration=20.0, mode="realtime")
    out = tmp_path / "out"
    subprocess.run([*CLI, "run", str(path), "--out", str(out), "--json"], capture_output=True, text=True, timeout=850)
    world_log = (next(out.iterdir()) / "logs" / "world.log").read_text(errors="replace")
    ticks = round(20.0 * load_scenario(path).runtime.world_hz)  # realtime steps are 1/world_hz
    assert "Closing transport" not in world_log, f"the world lost its Zenoh link:\n{world_log[-3000:]}"
    assert f"done: {ticks} ticks" in world_log, f"the world did not run all {ticks} ticks:\n{world_log[-3000:]}"


# --------------------------------------------------------------------------- range limiting


def test_states_come_only_from_the_cells_around_a_robot(tmp_path):
    """Three groups of three robots 40 m apart (R + margin = 9 m): each robot receives its group's
    states and never one from another group -- a command's rx lists name every state message taken in."""
    groups = [[(gx + dx, dy) for dx, dy in ((0.0, 0.0), (4.0, 0.0), (2.0, 3.5))] for gx in (0.0, 40.0, 80.0)]
    starts = [RobotStart(x=x, y=y, theta=0.3, v=0.2) for grp in groups for x, y in grp]
    scn = msgspec.structs.replace(load_scenario("paper-free"), init=ExplicitLayout(robot=starts), name="groups")
    path = write_scenario(tmp_path / "groups.toml", scn, duration=2.0)
    _g, run = zflock_run(path, tmp_path / "out")
    group_of = {i: i // 3 for i in range(9)}
    ticks = load_scenario(path).ticks
    rx = messages(run / "run.mcap", keys.cmd("RUN", 0))
    got: dict[int, int] = {i: 0 for i in range(9)}
    for m in rx:
        far = [s for s in m.rx_senders if group_of[s] != group_of[m.id]]
        assert not far, f"robot {m.id} (group {group_of[m.id]}) received states of far robots {far} at tick {m.tick}"
        got[m.id] += len(m.rx_senders)
    for i, n in got.items():
        assert n >= 2 * (ticks - 1), f"robot {i} received {n} states of its 2 group mates in {ticks} ticks"


# --------------------------------------------------------------------------- a robot dies, rejoins; Ctrl-C


def test_killed_robot_is_noticed_the_rest_go_on_it_rejoins_and_ctrl_c_cleans_up(tmp_path):
    out = tmp_path / "out"
    launcher_err = open(tmp_path / "launcher.err", "wb")
    launcher = subprocess.Popen(
        [*CLI, "run", "paper-free", "--robots", "6", "--duration", "1000", "--out", str(out)],
        stdout=subprocess.DEVNULL, stderr=launcher_err,
    )
    restarted = None
    try:
        world = until(lambda: next((p for p in children_of(launcher.pid) if "world" in cmdline(p)), None), 60, "the world process")
        until(lambda: sum(name_of(p).startswith("agent") for p in children_of(launcher.pid)) == 6, 60, "six robot processes")
        argv = cmdline(world)
        run_id, endpoint = argv[argv.index("--run") + 1], argv[argv.index("-e") + 1]
        kids = children_of(launcher.pid)
        # One entry per process, keyed by its subcommand and, for a robot, its id (the old key,
        # cmdline[3:5] = "agent --run", was the same for every robot: one robot's niceness was
        # checked). Mutant killed: launcher starting only robot 0 at ROBOT_NICE.
        nices = {name_of(p): nice_of(p) for p in kids}
        want = {"router", "record", "world", *(f"agent {i}" for i in range(6))}
        assert set(nices) == want, f"children of the launcher: {sorted(nices)}, expected {sorted(want)}"
        assert all((v == ROBOT_NICE) == k.startswith("agent") for k, v in nices.items()), f"niceness by process: {nices}"
        victim = next(p for p in kids if name_of(p) == "agent 2")
        dec = protocol.decoder()
        with zenoh.open(client_conf(endpoint)) as s:
            sub = s.declare_subscriber(keys.status(run_id), zenoh.handlers.FifoChannel(100000))
            statuses: list[protocol.WorldStatus] = []

            def pump():
                while (x := sub.try_recv()) is not None:
                    statuses.append(dec.decode(x.payload.to_bytes()))
                return statuses

            until(lambda: any(m.state == "running" and m.tick > 200 for m in pump()), 120, "the lockstep run past tick 200")
            killed_ns = time.time_ns()
            os.kill(victim, signal.SIGKILL)
            death = until(lambda: next((m for m in pump() if m.wall_ns > killed_ns and 2 not in m.alive), None), 10, "a status without robot 2")
            assert death.wall_ns - killed_ns < 1e9, f"the world noticed robot 2's death after {(death.wall_ns - killed_ns) / 1e9:.3f} s"
            until(lambda: pump()[-1].tick > death.tick + 200, 60, "ticks going on without robot 2")
            before_restart = statuses[-1].tick
            restarted = subprocess.Popen(  # no scenario file: it asks the world, and starts where its body is now
                [*CLI, "agent", "--run", run_id, "--id", "2", "-e", endpoint],
                stdout=open(tmp_path / "robot2-again.log", "wb"), stderr=subprocess.STDOUT,
            )
            back = until(lambda: next((m for m in pump() if m.tick > death.tick and 2 in m.alive), None), 60, "robot 2 alive again")
            until(lambda: pump()[-1].tick > back.tick + 200, 60, "ticks going on with robot 2 back")
            last_tick = statuses[-1].tick
        pids = [p for p in children_of(launcher.pid)] + [launcher.pid]
        launcher.send_signal(signal.SIGINT)
        rc = launcher.wait(timeout=90)
        assert rc == 130, f"zflock run after Ctrl-C: rc={rc}; {(tmp_path / 'launcher.err').read_text()[-2000:]}"
        restarted.wait(timeout=30)  # told by the world's 'aborted'
        left = [p for p in pids if alive(p)] + processes_mentioning(run_id)
        assert not left, f"processes left after Ctrl-C: {[(p, cmdline(p)) for p in left]}"
        folder = next(out.iterdir())
        mcap = folder / "run.mcap"
        rec = open_recording(mcap)
        assert not rec.truncated, f"the recording was not finished: {rec.note}"
        cmds2 = [m.tick for m in messages(mcap, keys.cmd("RUN", 0)) if m.id == 2]
        after = [t for t in cmds2 if t > back.tick]
        assert after, f"no command of the restarted robot 2 after tick {back.tick} (run reached {last_tick})"
        gap = [t for t in cmds2 if death.tick < t <= before_restart]
        assert not gap, f"robot 2 commanded at ticks {gap[:5]} while dead"
        # The death shows in the analysis as missing commands (status ticks bound it within a few ticks).
        missing = analyze(mcap).recording_info()["commands_missing"]
        hole = max(b - a - 1 for a, b in zip(cmds2, cmds2[1:]))
        dead_for = back.tick - death.tick
        assert missing >= hole >= 0.9 * dead_for, f"commands_missing {missing}, robot 2's longest gap {hole}, dead from status tick {death.tick} to {back.tick}"
    finally:
        stop_all(launcher, restarted)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--robots", "0"], "--robots"),
        (["--mode", "fast"], "--mode"),
        (["--drop-states", "1.5"], "--drop-states"),
        (["--duration", "-1"], "--duration"),
        (["--seed", "-4"], "--seed"),
        (["no-such-scenario"], "no scenario"),
        (["--local-robots", "99"], "--local-robots"),
    ],
)
def test_zflock_run_bad_arguments_exit_2(tmp_path, argv, message):
    r = subprocess.run([*CLI, "run", *argv, "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, f"zflock run {argv}: rc={r.returncode} stderr={r.stderr}"
    assert message in r.stderr, f"zflock run {argv}: {r.stderr}"
    assert not any(tmp_path.iterdir()), f"zflock run {argv} left {list(tmp_path.iterdir())}"


# --------------------------------------------------------------------------- what a robot holds, counts and logs (real sessions, this process)


def _standalone_session() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _state_msg(i: int, tick: int, t_s: float) -> protocol.RobotState:
    return protocol.RobotState(run="rt", tick=tick, t_ns=round(t_s * 1e9), id=i, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0)


def test_realtime_inbox_forgets_states_older_than_stale_after():
    """A robot's realtime inbox keeps the newest state per neighbour while it is at most
    ``runtime.stale_after`` of simulated time old (the Robot builds it from the scenario). Mutants
    killed: > stale -> >= stale, undelivered (radio-dropped) states kept, stale_after not converted to ns."""
    log = logging.getLogger("test-inbox")
    drops = Drops(log)
    scn = with_runtime(load_scenario("paper-free", robots=6), mode="realtime", stale_after=0.5)
    with _standalone_session() as s:
        robot = Robot(s, scn, 0, "rt", Node("robot0", log, StopSignals(()), drops), spec.start_of(initial_state(scn), 0))
        robot.close()
    inbox = robot.inbox  # the one the Robot built from the scenario
    assert isinstance(inbox, RealtimeInbox) and inbox.stale_ns == 500_000_000, inbox
    inbox.t_ns = round(1.0e9)
    inbox.add(_state_msg(1, 55, 0.55), True)
    inbox.add(_state_msg(1, 60, 0.6), True)  # a newer tick replaces the older
    inbox.add(_state_msg(2, 40, 0.4), True)
    inbox.add(_state_msg(3, 50, 0.5), True)  # exactly stale_after old: still young enough
    inbox.add(_state_msg(4, 90, 0.9), False)  # dropped by the radio: never held
    inbox.add(_state_msg(5, 200, 2.0), True)  # 1 s ahead of our clock: refused and counted
    got = {s.id: s.tick for s in inbox.take(round(1.0e9))}
    assert got == {1: 60, 3: 50}, f"at t = 1.0 s with stale_after 0.5 s: {got}"
    assert drops.counters.get("state_future") == 1, drops.counters
    assert {s.id for s in inbox.take(round(1.1e9))} == {1}, "at t = 1.1 s robot 3's state is 0.6 s old, robot 1's 0.5 s"


def test_realtime_robot_counts_every_missed_control_period():
    """run_realtime on a real session and clock, control_hz 10 (100 ms periods): 4 steps that take
    250 ms each miss 2 periods each (finished 150 ms after the next release: that one and the one
    after), 4 quick steps miss none; every step is counted. Mutants killed: misses not counted, one
    per late step instead of the periods lost, the skipped periods stepped anyway."""
    log = logging.getLogger("test-deadlines")
    scn = with_runtime(load_scenario("paper-free", robots=2), mode="realtime", control_hz=10.0)
    node = Node("robot0", log, StopSignals(()), Drops(log))
    with _standalone_session() as s:
        robot = Robot(s, scn, 0, "rt", node, spec.start_of(initial_state(scn), 0))
        try:
            steps: list[float] = []

            def step(odom, seq):  # the robot's work, made slow on purpose for the first four
                steps.append(time.monotonic())
                s.put(keys.odom("rt", 0), protocol.encode(odom))  # a world holding its tick: fresh, else the robot brakes
                robot.counters["control_steps"] += 1
                if len(steps) <= 4:
                    time.sleep(0.25)
                if len(steps) == 8:
                    node.stop.requested = True  # as SIGTERM would: the loop ends after this step

            robot.realtime_step = step
            od = protocol.Odometry(run="rt", tick=0, t_ns=0, id=0, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0)
            s.put(keys.odom("rt", 0), protocol.encode(od))
            robot.run_realtime(node.stop)
        finally:
            robot.close()
    misses = robot.counters["deadline_misses"]
    assert robot.counters["control_steps"] == 8 and 8 <= misses <= 10, f"8 steps, 4 of 250 ms at 100 ms periods: {robot.counters}"
    gaps = np.diff(steps)
    assert np.all(gaps[4:] < 0.19), f"after the slow steps the loop is back on its period: gaps {np.round(gaps, 3).tolist()}"


def test_drop_log_is_rate_limited_per_reason_and_every_drop_counted(caplog):
    """Drops logs the first of each reason at once and then at most once per interval, with the
    running count; every drop is counted; a callback's exception is counted, not raised. Mutants
    killed: the interval per node instead of per reason, the count of the last call logged instead
    of the total, guard re-raising."""
    log = logging.getLogger("test-drops")
    d = Drops(log, interval_s=0.3)
    with caplog.at_level(logging.WARNING, logger="test-drops"):
        t0 = time.monotonic()
        for i in range(50):
            d.count("state_malformed", f"#{i}")
        d.count("cmd_bad_id", "robot 99", n=3)
        assert [r.getMessage() for r in caplog.records] == ["dropped (state_malformed, 1 so far): #0", "dropped (cmd_bad_id, 3 so far): robot 99"]
        until(lambda: time.monotonic() - t0 >= 0.3, 5, "the log interval to pass")
        d.count("state_malformed", "later")
        d.count("state_malformed", "too soon")
        d.guard(lambda sample: 1 / 0, "odom")("sample")
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs[2:] == ["dropped (state_malformed, 51 so far): later", "dropped (callback_error_odom, 1 so far): ZeroDivisionError('division by zero')"], msgs
    assert d.counters == {"state_malformed": 52, "cmd_bad_id": 3, "callback_error_odom": 1}, d.counters


# --------------------------------------------------------------------------- zflock run: re-subscription, time_scale, failures, SIGTERM


def test_robots_resubscribe_as_they_move_and_keep_their_neighbours(tmp_path):
    """Two robots 5 m apart driving along x at 2 m/s for 3 s with cells of 2 m and a 0.5 m margin:
    after ~3.5 m robot 1 is outside the disc (R + margin = 8.5 m) around where robot 0 first
    subscribed, so only re-subscribing (every margin/2 = 0.25 m) keeps the pair together. Lockstep
    must still equal zflock sim. Mutants killed: no re-subscription, re-subscribing around the old
    position, the old cells undeclared before the new ones are declared (a gap drops a state)."""
    starts = [RobotStart(x=0.0, y=0.0, theta=0.0, v=2.0), RobotStart(x=5.0, y=0.0, theta=0.0, v=2.0)]
    scn = msgspec.structs.replace(load_scenario("paper-free"), init=ExplicitLayout(robot=starts), name="movers")
    scn = with_runtime(msgspec.structs.replace(scn, params=msgspec.structs.replace(scn.params, theta_r=0.0)), cell_size=2.0, subscribe_margin=0.5)
    path = write_scenario(tmp_path / "movers.toml", scn, duration=3.0)
    g, run = zflock_run(path, tmp_path / "out")
    final = trajectory(run / "run.mcap")[-1]
    assert final[0, 0] > 5.0 and final[1, 0] > 10.0, f"the robots should have moved > 5 m: {final[:, :2]}"
    resubs = {n: c["resubscriptions"] for n, c in g["health"].items() if n.startswith("robot")}
    assert all(v >= 20 for v in resubs.values()), f"~6 m at one re-subscription per 0.25 m: {resubs}"
    ticks = load_scenario(path).ticks
    cmds = messages(run / "run.mcap", keys.cmd("RUN", 0))
    got = {i: sorted(t for m in cmds if m.id == i for t in m.rx_sender_ticks) for i in (0, 1)}
    # every state of ticks 0..K-2 (the last may arrive too), each once: nothing lost while cells changed
    missing = {i: sorted(set(range(ticks - 1)) - set(v))[:5] for i, v in got.items()}
    assert not any(missing.values()) and all(len(v) == len(set(v)) for v in got.values()), (
        f"states received per robot {({i: len(v) for i, v in got.items()})}, missing {missing}")
    alone = [(c.id, c.tick) for c in cmds if c.tick >= 1 and c.neighbours != [1 - c.id]]
    assert not alone, f"(robot, tick) that commanded without the other robot: {alone[:10]}"
    check_equals_sim(load_scenario(path), [run], "two movers, 3 s")


def test_realtime_time_scale_paces_world_and_robots(tmp_path):
    """time_scale 0.5: the world's simulated clock runs at half the wall clock (its status messages'
    wall_ns against t_ns) and each robot still commands control_hz times per simulated second.
    Mutants killed: the world's period without time_scale, the robots' period without it."""
    path = write_scenario(tmp_path / "slow.toml", load_scenario("paper-free", robots=3), duration=2.0, mode="realtime", time_scale=0.5)
    g, run = zflock_run(path, tmp_path / "out")
    mcap = run / "run.mcap"
    status = [m for m in messages(mcap, keys.status("RUN")) if m.t_ns > 0]
    assert len(status) >= 3 and status[-1].state == "done", [(m.state, m.t_ns) for m in status]
    (t0, w0), (t1, w1) = (status[0].t_ns, status[0].wall_ns), (status[-1].t_ns, status[-1].wall_ns)
    wall_per_sim = (w1 - w0) / (t1 - t0)
    assert 1.7 <= wall_per_sim <= 3.0, f"time_scale 0.5: {wall_per_sim:.2f} wall s per simulated s (expected 2)"
    cmds = [m for m in messages(mcap, keys.cmd("RUN", 0)) if t0 <= m.t_ns <= t1]
    per_sim_s = np.bincount([c.id for c in cmds], minlength=3) / ((t1 - t0) * 1e-9)
    hz = load_scenario(path).runtime.control_hz
    assert np.all((0.6 * hz <= per_sim_s) & (per_sim_s <= 1.4 * hz)), f"commands per simulated second {per_sim_s.round(1).tolist()}, control_hz {hz:g}"


def _launch(tmp_path: Path, *argv: str) -> tuple[subprocess.Popen, Path]:
    err = tmp_path / "launcher.err"
    proc = subprocess.Popen([*CLI, "run", *argv, "--out", str(tmp_path / "out")], stdout=subprocess.PIPE, stderr=open(err, "wb"))
    return proc, err


def _running_world(launcher: subprocess.Popen, past_tick: int) -> tuple[str, str]:
    """(run id, endpoint) once the launcher's world has run past ``past_tick``."""
    world = until(lambda: next((p for p in children_of(launcher.pid) if name_of(p) == "world"), None), 60, "the world process")
    argv = cmdline(world)
    run_id, endpoint = argv[argv.index("--run") + 1], argv[argv.index("-e") + 1]
    with zenoh.open(client_conf(endpoint)) as s:
        sub = s.declare_subscriber(keys.status(run_id), zenoh.handlers.FifoChannel(10000))
        dec = protocol.decoder()

        def past() -> bool:
            while (x := sub.try_recv()) is not None:
                if dec.decode(x.payload.to_bytes()).tick > past_tick:
                    return True
            return False

        until(past, 90, f"the run past tick {past_tick}")
    return run_id, endpoint


def test_zflock_run_exits_1_when_a_node_it_needs_dies_for_good(tmp_path):
    """The recorder SIGKILLed mid-run is started again (into the run's next part) up to
    ``supervise.MAX_RESTARTS`` times; killed once more, ``zflock run`` stops the run, says which
    node died, keeps the recordings and exits 1, leaving no process behind. Mutants killed: exit 0
    on a failure, the failure not reported, no restart (the run ends at the first death), restarts
    without end, a run that waits on for the dead recorder."""
    launcher, err = _launch(tmp_path, "paper-free", "--robots", "3", "--duration", "1000")
    killed: list[int] = []
    try:
        run_id, _ = _running_world(launcher, 50)
        for _ in range(MAX_RESTARTS + 1):
            recorder = until(lambda: next((p for p in children_of(launcher.pid) if name_of(p) == "record" and p not in killed), None),
                             60, f"recorder number {len(killed) + 1}")
            os.kill(recorder, signal.SIGKILL)
            killed.append(recorder)
        rc = launcher.wait(timeout=90)
    finally:
        stop_all(launcher)
    text = err.read_text()
    assert rc == 1, f"zflock run after its recorder died {len(killed)} times: rc {rc}\n{text[-2000:]}"
    assert text.count("recorder exited with -9") == MAX_RESTARTS + 1 and f"for the {MAX_RESTARTS + 1}th time" in text, text[-2000:]
    left = processes_mentioning(run_id)
    assert not left, f"processes left: {[(p, cmdline(p)) for p in left]}"
    assert open_recording(next((tmp_path / "out").iterdir()) / "run.mcap").truncated, "the recorder was killed: its file has no summary"


def test_sigterm_to_zflock_run_stops_everything_and_finishes_the_recording(tmp_path):
    """SIGTERM to the launcher (as systemd or docker stop sends): the world is told first and says
    'aborted', every node exits, the recording is finished (summary and index), exit status 130.
    Mutants killed: SIGTERM not handled (the launcher dies, children left), the recorder killed
    before it finished, exit status 0."""
    launcher, err = _launch(tmp_path, "paper-free", "--robots", "3", "--duration", "1000")
    try:
        run_id, _ = _running_world(launcher, 50)
        pids = [*children_of(launcher.pid), launcher.pid]
        launcher.send_signal(signal.SIGTERM)
        rc = launcher.wait(timeout=90)
    finally:
        stop_all(launcher)
    assert rc == 130, f"zflock run after SIGTERM: rc {rc}\n{err.read_text()[-2000:]}"
    left = [p for p in pids if alive(p)] + processes_mentioning(run_id)
    assert not left, f"processes left after SIGTERM: {[(p, cmdline(p)) for p in left]}"
    mcap = next((tmp_path / "out").iterdir()) / "run.mcap"
    rec = open_recording(mcap)
    assert not rec.truncated, rec.note
    last = messages(mcap, keys.status("RUN"))[-1]
    assert last.state == "aborted" and last.tick > 50, last


def test_zflock_run_warns_about_a_start_outside_the_theorem(tmp_path):
    """README: 'a start outside the basin where the guarantees hold is a warning, not silence' --
    for zflock run too, not only zflock sim. (Written as a strict xfail while zflock run started
    silently; the launcher has warned since.) Mutant killed: the warnings not printed."""
    starts = [RobotStart(x=0.0, y=0.0), RobotStart(x=40.0, y=0.0)]
    scn = msgspec.structs.replace(load_scenario("paper-free"), init=ExplicitLayout(robot=starts), name="apart")
    path = write_scenario(tmp_path / "apart.toml", scn, duration=0.1)
    r = subprocess.run([*CLI, "run", str(path), "--out", str(tmp_path / "out"), "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["precondition"]["ok"] is False, "the run's own analysis knows"
    assert "G(0) is not connected" in r.stderr, f"no warning at the start of the run: {r.stderr[-2000:]}"


@pytest.mark.slow
def test_bench_runtime_prints_its_table_in_a_tiny_mode(tmp_path, capsys, monkeypatch):
    """python -m zflock.tools.bench.runtime --parts realtime with 3 robots for 1 s: its rows, and
    the deadline accounting of the robots' health (steps + missed = the periods they ran)."""
    from zflock.tools.bench import runtime as bench

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    assert bench.main(["--parts", "realtime", "--realtime-robots", "3", "--realtime-duration", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("zflock runtime benchmark (") and all(line.startswith("  ") for line in lines[1:]), lines
    names = [re.split(r"\s{2,}", line.strip())[0] for line in lines[1:]]
    assert names[0] == "realtime random, 3 robots at 50 Hz" and "CPU, all processes" in names and "commands missing from the recording" in names, names
    steps, missed = re.search(r"(\d+) control steps, (\d+) missed", lines[1]).groups()
    assert int(steps) >= 0.5 * 3 * 50 * 1.0, f"3 robots at 50 Hz for 1 s: {lines[1]}"
    pct = float(re.search(r"([\d.]+) % deadlines met", lines[1]).group(1))
    assert pct == pytest.approx(100 * int(steps) / (int(steps) + int(missed)), abs=0.01), lines[1]
