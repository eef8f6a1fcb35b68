"""The distributed runtime end to end: real router, recorder, world and robot processes on loopback.

- lockstep runs equal ``world.sim.simulate`` within 1e-9 on positions at every tick, and each other;
- realtime runs meet the flocking goals (full length: slow; a short smoke by default);
- range limiting: robots receive only the states of robots in the cells around them;
- a robot killed mid-run is noticed within a second, the rest go on, a restarted one rejoins;
  Ctrl-C to ``zflock run`` leaves no process behind and a finished MCAP.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from zflock import keys, protocol
from zflock.config import (
    ExplicitLayout,
    RobotStart,
    Scenario,
    Timing,
    load_scenario,
    to_toml,
)
from zflock.recording import open_recording
from zflock.tools.analyze import analyze
from zflock.tools.launcher import ROBOT_NICE
from zflock.world.sim import simulate

CLI = [sys.executable, "-m", "zflock.tools.cli"]


# --------------------------------------------------------------------------- helpers (test_faults uses them too)


def write_scenario(path: Path, scn: Scenario, duration: float | None = None, **runtime) -> Path:
    if duration is not None:
        scn = msgspec.structs.replace(scn, timing=Timing(dt=scn.timing.dt, duration=duration))
    if runtime:
        scn = msgspec.structs.replace(scn, runtime=msgspec.structs.replace(scn.runtime, **runtime))
    path.write_text(to_toml(scn))
    return path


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
    rec = open_recording(mcap)
    assert not rec.truncated, rec.note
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


def goals_failed(g: dict) -> list[str]:
    """The flocking goals a run's JSON does not meet."""
    bad = []
    if g["t_heading_s"] is None:
        bad.append("heading never converged")
    if g["t_speed_s"] is None:
        bad.append("speed never converged")
    if g["collisions"]:
        bad.append(f"{g['collisions']} ticks with a collision (d_min {g['d_min']:.3f})")
    if not g["connected"]:
        bad.append("graph not connected")
    if g["max_abs_u"] > g["bound_u"] or g["max_abs_tau"] > g["bound_tau"]:
        bad.append("a command above its bound")
    if g["obstacle_clearance"] is not None and g["obstacle_contacts"]:
        bad.append("obstacle contact")
    return bad


def children_of(pid: int) -> list[int]:
    """Direct children of ``pid`` from /proc (no psutil)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def cmdline(pid: int) -> list[str]:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def nice_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def alive(pid: int) -> bool:
    """Running (a zombie is dead: it only waits for its parent to reap it)."""
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def processes_mentioning(text: str) -> list[int]:
    return [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit() and text in " ".join(cmdline(int(d.name))) and alive(int(d.name))]


def until(cond, timeout_s: float, what: str, step=None):
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s: {what}")
        if step:
            step()
        time.sleep(0.02)


# --------------------------------------------------------------------------- lockstep = sim


def check_equals_sim(scn: Scenario, runs: list[Path], label: str) -> None:
    ref = simulate(scn, keep_trajectory=True).trajectory
    trajs = [trajectory(f / "run.mcap") for f in runs]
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
        for p in (launcher, robot):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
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


@pytest.mark.slow
@pytest.mark.timeout(1200)
@pytest.mark.parametrize("name", ["paper-free", "paper-obstacle"])
def test_realtime_full_length_meets_goals(tmp_path, name):
    g, _run = zflock_run(name, tmp_path / "out", "--mode", "realtime", timeout_s=3600)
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
    """Three groups of three robots 40 m apart (R + margin = 10 m): each robot receives its group's
    states and never one from another group -- the RxLog lists every state message taken in."""
    groups = [[(gx + dx, dy) for dx, dy in ((0.0, 0.0), (4.0, 0.0), (2.0, 3.5))] for gx in (0.0, 40.0, 80.0)]
    starts = [RobotStart(x=x, y=y, theta=0.3, v=0.2) for grp in groups for x, y in grp]
    scn = msgspec.structs.replace(load_scenario("paper-free"), init=ExplicitLayout(robot=starts), name="groups")
    path = write_scenario(tmp_path / "groups.toml", scn, duration=2.0)
    _g, run = zflock_run(path, tmp_path / "out")
    group_of = {i: i // 3 for i in range(9)}
    ticks = load_scenario(path).ticks
    rx = messages(run / "run.mcap", keys.rx("RUN", 0))
    got: dict[int, int] = {i: 0 for i in range(9)}
    for m in rx:
        far = [s for s in m.senders if group_of[s] != group_of[m.id]]
        assert not far, f"robot {m.id} (group {group_of[m.id]}) received states of far robots {far} at tick {m.tick}"
        got[m.id] += len(m.senders)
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
        argv = cmdline(world)
        run_id, endpoint = argv[argv.index("--run") + 1], argv[argv.index("-e") + 1]
        kids = children_of(launcher.pid)
        nices = {" ".join(cmdline(p)[3:]): nice_of(p) for p in kids}  # the whole command line: one entry per robot
        assert all((v == ROBOT_NICE) == k.startswith("agent") for k, v in nices.items()), f"niceness by process: {nices}"
        victim = next(p for p in kids if "agent" in cmdline(p) and cmdline(p)[cmdline(p).index("--id") + 1] == "2")
        conf = zenoh.Config()
        for k, v in (("mode", '"client"'), ("connect/endpoints", f'["{endpoint}"]'), ("scouting/multicast/enabled", "false")):
            conf.insert_json5(k, v)
        dec = protocol.decoder()
        with zenoh.open(conf) as s:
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
        for p in (launcher, restarted):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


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
