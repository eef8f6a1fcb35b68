"""A world process killed mid-run and restarted from its checkpoint goes on where it was.

Real router, recorder, world and robot processes, started one by one. The world writes its
checkpoint every tick (``--checkpoint``); it is SIGKILLed mid-run, and a new world process is
started with ``--resume``. The robots wait for it (``runtime.run_timeout``), send again the
command of the tick it republishes (``agent.ending.LastCommand``), and the run ends done with a
trajectory equal to ``zflock sim`` within 1e-9, as if the world had never gone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

import msgspec
import numpy as np
import pytest
from helpers import CLI, children_of, cmdline, stop_all, until, write_scenario
from test_recorder_restart import _Nodes
from test_runtime import check_equals_sim, trajectory

from zflock.config import load_scenario, with_overrides
from zflock.errors import CheckpointError
from zflock.world import checkpoint
from zflock.world.sim import simulate
from zflock.world.tick import nothing_applied

RUN = "resume"


def test_a_killed_world_restarted_from_its_checkpoint_finishes_the_run_as_sim(tmp_path):
    """Kills: a resumed world starting at X_0 or at the next tick (the trajectory jumps), one that
    waits for no robot at its first tick (every robot braked there), robots that drop the repeated
    tick (the world times them out: braked, the run differs from sim), a checkpoint written before
    the state it names was published."""
    scn = with_overrides(load_scenario("paper-free", seed=5), robots=6, duration=4.0)
    path = write_scenario(tmp_path / "free.toml", scn, run_timeout=60.0, robot_timeout=30.0)
    scn = load_scenario(path)
    ckpt = tmp_path / "world.ckpt"
    out = tmp_path / "run"
    out.mkdir()
    nodes = _Nodes(tmp_path, RUN)
    try:
        rec = nodes.node("recorder", "record", str(path), "--out", str(out / "run.mcap"))
        robots = [nodes.node(f"robot{i}", "agent", "--id", str(i), str(path)) for i in range(scn.robots)]
        world = nodes.node("world", "world", str(path), "--checkpoint", str(ckpt))
        until(lambda: nodes.tick() > 150 or world.poll() is not None, 120, "the run past tick 150", interval_s=0.005)
        os.kill(world.pid, signal.SIGKILL)
        world.wait(timeout=10)
        killed_at = checkpoint.read(ckpt, RUN, scn, scn.ticks)[0]
        again = nodes.node("world2", "world", str(path), "--checkpoint", str(ckpt), "--resume")
        assert again.wait(timeout=180) == 0, nodes.log("world2")
        codes = [p.wait(timeout=60) for p in robots]
        assert codes == [0] * scn.robots, f"robot exit codes {codes}\n{nodes.log('robot0')}"
        assert rec.wait(timeout=60) == 0, nodes.log("recorder")
    finally:
        nodes.close()
    assert 150 <= killed_at < scn.ticks - 1, f"the world was killed at tick {killed_at}: not mid-run"
    check_equals_sim(scn, [out], f"6 robots, world killed at tick {killed_at} and resumed")
    log = "".join(nodes.log(f"robot{i}") for i in range(scn.robots))
    assert "world back at tick" in log, "no robot said its world came back"


def test_a_checkpoint_of_another_run_or_flock_or_not_one_is_refused(tmp_path):
    """Kills: a resume that takes any file (another run's state would teleport the flock)."""
    scn = with_overrides(load_scenario("paper-free"), robots=4)
    from zflock.layouts import initial_state

    p = tmp_path / "c"
    checkpoint.write(p, "runA", scn, 7, 70_000_000, initial_state(scn), nothing_applied(4))
    assert checkpoint.read(p, "runA", scn, scn.ticks)[0] == 7
    for run, other, needle in [("runB", scn, "not 'runB'"), ("runA", with_overrides(scn, robots=5), "5 robots")]:
        with pytest.raises(CheckpointError, match=needle):
            checkpoint.read(p, run, other, other.ticks)
    with pytest.raises(CheckpointError, match="outside"):
        checkpoint.read(p, "runA", scn, 5)
    Path(p).write_bytes(b"\x93garbage")
    with pytest.raises(CheckpointError, match="no zflock world checkpoint"):
        checkpoint.read(p, "runA", scn, scn.ticks)


def _child(launcher: int, name: str) -> int | None:
    return next((p for p in children_of(launcher) if len(cmdline(p)) > 3 and cmdline(p)[3] == name), None)


def _checkpoint_tick(folder: Path, scn) -> int:
    try:
        return checkpoint.read(folder / "world.ckpt", folder.name, scn, scn.ticks)[0]
    except CheckpointError:
        return -1


def test_zflock_run_restarts_a_killed_world_and_recorder_and_the_run_equals_sim(tmp_path):
    """``zflock run`` as a user runs it; its world SIGKILLed mid-run, then its recorder: the
    launcher starts each again (the world from its checkpoint, the recorder into a second part),
    the run ends done (exit 0) and its report reads both parts: the robots and bounds of ``zflock
    sim``, convergence no later and d_min no smaller than sim's (the gap can only hide), a trajectory
    equal to sim within 1e-9 wherever a part holds it, one recording gap (what the killed recorder
    held unwritten). Kills: a launcher that ends the run when its world dies (as before),
    a restarted world without --resume (from X_0: the trajectory jumps), a report of the first
    part only (its last tick short of the run's)."""
    scn = with_overrides(load_scenario("paper-free", seed=9), robots=5, duration=20.0)
    path = write_scenario(tmp_path / "free.toml", scn, run_timeout=60.0)
    scn = load_scenario(path)
    out = tmp_path / "out"
    err = open(tmp_path / "launcher.err", "wb")
    launcher = subprocess.Popen([*CLI, "run", str(path), "--out", str(out), "--json"], stdout=subprocess.PIPE, stderr=err)
    try:
        folder = until(lambda: next(iter(out.iterdir()), None) if out.exists() else None, 60, "the run folder")
        until(lambda: _checkpoint_tick(folder, scn) > 120, 120, "the world past tick 120", interval_s=0.005)
        os.kill(until(lambda: _child(launcher.pid, "world"), 10, "the world process"), signal.SIGKILL)
        killed_at = _checkpoint_tick(folder, scn)
        until(lambda: _checkpoint_tick(folder, scn) > killed_at + 100, 120, "the restarted world 100 ticks on", interval_s=0.005)
        os.kill(until(lambda: _child(launcher.pid, "record"), 10, "the recorder process"), signal.SIGKILL)
        stdout, _ = launcher.communicate(timeout=300)
    finally:
        stop_all(launcher)
    log = (tmp_path / "launcher.err").read_text(errors="replace")
    assert launcher.returncode == 0, f"zflock run rc {launcher.returncode}\n{log[-3000:]}"
    assert "world exited with -9" in log and "recorder exited with -9" in log, log[-2000:]
    doc = json.loads(stdout)
    rec = doc["recording"]
    assert [Path(p).name for p in rec["parts"]] == ["run.mcap", "run.part2.mcap"] and len(rec["gaps"]) == 1, rec
    want = msgspec.to_builtins(simulate(scn).goals)
    got = {k: doc[k] for k in ("robots", "bound_u", "bound_tau", "connected")}
    assert got == pytest.approx({k: want[k] for k in got}), f"goals of both parts {got}\nzflock sim {want}"
    # The gap can only hide: a violation there makes convergence look earlier, a closer pair is unseen.
    hidden = {k: (doc[k], want[k]) for k in ("t_speed_s", "t_heading_s") if doc[k] > want[k] + 1e-9}
    assert not hidden and doc["d_min"] >= want["d_min"] - 1e-9, f"gap {rec['gaps']}: analysis {hidden}, d_min {doc['d_min']} vs sim {want['d_min']}"
    traj = trajectory(folder)
    ref = simulate(scn, keep_trajectory=True).trajectory
    held = ~np.isnan(traj[..., 0]).any(axis=1)
    assert held[: killed_at + 50].all() and held[-1], f"ticks missing around the world's restart at {killed_at}: {np.flatnonzero(~held)[:10]}"
    err_m = float(np.abs(traj[held][..., :2] - ref[held][..., :2]).max())
    assert err_m <= 1e-9, f"world killed at tick {killed_at}, resumed: {err_m} m from zflock sim"


def test_a_resumed_worlds_checkpoints_are_the_newest_and_a_torn_slot_leaves_the_other(tmp_path):
    """Kills: slots numbered from 1 again after a resume (the old world's later tick would win), a
    reader that trusts a slot whose bytes were torn by a kill (CRC)."""
    from zflock.layouts import initial_state

    scn = with_overrides(load_scenario("paper-free"), robots=4)
    st, ap, p = initial_state(scn), nothing_applied(4), tmp_path / "c"
    w = checkpoint.Writer(p, "r", scn)
    for k in range(10):
        w.write(k, k, st, ap)
    w.close()
    again = checkpoint.Writer(p, "r", scn)  # the resumed world, from tick 9 back to tick 3 (say)
    again.write(3, 3, st, ap)
    assert checkpoint.read(p, "r", scn, 100)[0] == 3, "a resumed world's checkpoint lost to the old world's"
    again.write(4, 4, st, ap)
    again.close()
    data = bytearray(p.read_bytes())
    slot = (again.seq % 2) * again.slot  # the newest (tick 4): tear it
    data[slot + 40] ^= 0xFF
    p.write_bytes(bytes(data))
    assert checkpoint.read(p, "r", scn, 100)[0] == 3, "a torn slot was read, or the whole one lost with it"


class _Proc:
    def __init__(self, rc: int | None) -> None:
        self.returncode = rc

    def poll(self) -> int | None:
        return self.returncode


class _Launch:
    """A launcher's children as the supervisor sees them (unit test of its decisions: no processes)."""

    def __init__(self, **rcs: int | None) -> None:
        from zflock.tools.launcher import Child

        self.children = [Child(name, _Proc(rc), Path(f"{name}.log"), [name]) for name, rc in rcs.items()]
        self.restarted: list[tuple[str, list[str]]] = []

    def restart(self, old, extra):
        self.restarted.append((old.name, extra))
        new = type(old)(old.name, _Proc(None), old.log, old.argv + extra)
        self.children[self.children.index(old)] = new
        return new

    def tail(self, child) -> str:
        return ""


def test_the_supervisor_restarts_what_died_not_what_ended():
    """Kills: a recorder started again after it ended by itself at the world's done (the run then
    waits on a recorder with nothing to record), a world restarted without --resume, one restarted
    when it never wrote a checkpoint, restarts without end."""
    from zflock import protocol
    from zflock.errors import LaunchError
    from zflock.nodes.runner import StopSignals
    from zflock.tools.supervise import MAX_RESTARTS, Supervisor

    scn = load_scenario("paper-free")
    done = protocol.WorldStatus(run="r", tick=10, t_ns=0, state="done", ticks=10, alive=[], wall_ns=0)
    running = protocol.WorldStatus(run="r", tick=5, t_ns=0, state="running", ticks=10, alive=[], wall_ns=0)
    stop = StopSignals()

    la = _Launch(world=None, recorder=0, router=None)
    sup = Supervisor(la, scn, "r", stop, lambda: True)
    sup.last = done
    assert not sup.check() and la.restarted == [], f"a recorder that ended at done was restarted: {la.restarted}"

    la = _Launch(world=-9, recorder=-9, router=None)
    sup = Supervisor(la, scn, "r", stop, lambda: True)
    sup.last = running
    assert not sup.check() and la.restarted == [("world", ["--resume"]), ("recorder", [])], la.restarted

    la = _Launch(world=1, recorder=None, router=None)
    assert Supervisor(la, scn, "r", stop, lambda: False).check() and la.restarted == [], "a world with no checkpoint restarted"

    la = _Launch(world=None, recorder=-9, router=None)
    sup = Supervisor(la, scn, "r", stop, lambda: True)
    sup.last = running
    with pytest.raises(LaunchError, match=f"for the {MAX_RESTARTS + 1}th time"):
        for _ in range(MAX_RESTARTS + 1):
            sup.check()
            la.children[1].proc.returncode = -9
