"""The recorder as a process that fails: killed and restarted into a run (a new part of it), and a
world that goes away (the recorder finishes after ``runtime.run_timeout``, not before, never hangs).

Every node is a real OS process on a real router (``zflock run`` cannot restart its recorder, so
the nodes are started here one by one); the recordings are read back as files.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import msgspec
import zenoh
from helpers import CLI, client_conf, free_port, stop_all, until, write_scenario, zflock
from mcap.reader import make_reader

from zflock import keys, protocol
from zflock.config import load_scenario
from zflock.nodes.recorder import WORLD_LOST_EXIT
from zflock.recording import PART_RECORD, open_recording

SEED = 11


class _Nodes:
    """A router and the nodes of one run started one by one, each with its log in ``tmp``."""

    def __init__(self, tmp: Path, run: str) -> None:
        self.tmp, self.run = tmp, run
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.procs: list[subprocess.Popen] = []
        self.router = self.start("router", "router", "-l", self.endpoint)
        self.session = until(self._open, 30, f"a session to the router at {self.endpoint}")
        self.statuses: list[protocol.WorldStatus] = []
        self._status = self.session.declare_subscriber(keys.status(run), zenoh.handlers.FifoChannel(100000))
        self._dec = protocol.decoder(protocol.WorldStatus)

    def _open(self):
        try:
            return zenoh.open(client_conf(self.endpoint))
        except zenoh.ZError:
            return None

    def start(self, log: str, *args: str) -> subprocess.Popen:
        p = subprocess.Popen([*CLI, *args], stdout=open(self.tmp / f"{log}.log", "ab"), stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def node(self, log: str, *args: str) -> subprocess.Popen:
        return self.start(log, *args, "--run", self.run, "-e", self.endpoint)

    def tick(self) -> int:
        """The world's latest tick (from its status messages), -1 before any."""
        while (s := self._status.try_recv()) is not None:
            self.statuses.append(self._dec.decode(s.payload.to_bytes()))
        return max((m.tick for m in self.statuses if m.state == "running"), default=-1)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")[-3000:]

    def close(self) -> None:
        self.session.close()
        stop_all(*self.procs)


def _run_with_robots(tmp: Path, run: str, scn_path: Path, robots: int) -> tuple[_Nodes, subprocess.Popen]:
    nodes = _Nodes(tmp, run)
    world = nodes.node("world", "world", str(scn_path))
    for i in range(robots):  # no scenario file: they ask the world
        nodes.node(f"robot{i}", "agent", "--id", str(i))
    return nodes, world


def _summary_and_odom_ticks(path: Path, run: str) -> tuple:
    """What the ``mcap`` library itself reads of a finished file: its summary, and its odometry ticks in order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        ticks = [msgspec.json.decode(m.data)["tick"] for _s, _c, m in reader.iter_messages(topics=[keys.channel(keys.odom(run, 0))])]
    return summary, ticks


def test_a_recorder_killed_and_restarted_writes_a_second_part_and_analyze_reads_one_run(tmp_path):
    """SIGKILL of the recorder at tick ~300 of a 15-robot lockstep run, then the same ``zflock record``
    again: run.mcap (truncated) stays, run.part2.mcap goes on to the end; ``zflock analyze`` of the
    folder is one run of 15 robots with the bounds and convergence of ``zflock sim``, its last
    tick the run's, the hole reported as a recording gap; run.mcap alone still says 15 robots and
    the same bounds. Mutants killed: a restart that overwrites run.mcap (part 1 lost, first tick
    not 0), a new file without the first part's epoch (log times restart), analyze of a folder
    taking one file, duplicates counted twice, the gap counted as missing commands, the robot
    count from the last tick of a truncated file."""
    run = "restart"
    scn_path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free", seed=SEED), duration=12.0)
    scn = load_scenario(str(scn_path))
    out = tmp_path / "out"
    out.mkdir()
    mcap = out / "run.mcap"
    nodes, world = _run_with_robots(tmp_path, run, scn_path, scn.robots)
    try:
        first = nodes.node("recorder1", "record", "--out", str(mcap))
        until(lambda: nodes.tick() >= 300 or world.poll() is not None, 120, "the run past tick 300")
        os.kill(first.pid, signal.SIGKILL)
        first.wait(timeout=30)
        killed_at = nodes.tick()
        second = nodes.node("recorder2", "record", "--out", str(mcap))
        rc_world = world.wait(timeout=180)
        rc_rec = second.wait(timeout=60)
    finally:
        nodes.close()
    assert rc_world == 0 and rc_rec == 0, f"world rc {rc_world}, restarted recorder rc {rc_rec}\n{nodes.log('recorder2')}"
    part1, part2 = open_recording(mcap), open_recording(out / "run.part2.mcap")
    assert part1.truncated and not part2.truncated, (part1.note, part2.note)
    assert (part1.info.part, part2.info.part, part2.info.epoch_ns) == (1, 2, part1.info.epoch_ns), (part1.info, part2.info)
    first_tick = int(part2.metadata[PART_RECORD]["first_tick"])
    assert killed_at < first_tick < scn.ticks, f"part 2 starts at tick {first_tick}; recorder 1 killed at tick {killed_at}"

    sim = json.loads(zflock("sim", str(scn_path), "--json", timeout=300).stdout)
    res = zflock("analyze", str(out), "--json", timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads(res.stdout)
    rec = doc["recording"]
    assert [Path(p).name for p in rec["parts"]] == ["run.mcap", "run.part2.mcap"], rec["parts"]
    assert rec["first_tick"] == 0 and len(rec["gaps"]) == 1, rec["gaps"]
    lo, hi = rec["gaps"][0]
    assert killed_at - 60 < lo <= hi < first_tick, f"gap {lo}..{hi}; recorder killed at tick {killed_at}, part 2 from {first_tick}"
    assert rec["commands_missing"] == 0 and rec["undecodable"] == {}, rec
    got = {k: doc[k] for k in ("robots", "bound_u", "bound_tau", "t_speed_s", "t_heading_s", "connected", "precondition_ok")}
    want = {k: sim[k] for k in got}
    assert got == want, f"analysis of both parts {got}; zflock sim {want}"
    assert doc["ticks"] == sim["ticks"] - (hi - lo + 1), f"{doc['ticks']} ticks analysed, zflock sim {sim['ticks']}, gap {lo}..{hi}"
    text = zflock("analyze", str(mcap), str(out / "run.part2.mcap"), timeout=300)
    said = text.stdout
    assert text.returncode == 0 and "one run in 2 files" in said and f"recording gaps (ticks no file holds): {lo}..{hi}" in said, said[-2000:]

    alone = json.loads(zflock("analyze", str(mcap), "--json", timeout=300).stdout)
    got = {k: alone[k] for k in ("robots", "bound_u", "bound_tau")}
    assert got == {"robots": 15, "bound_u": sim["bound_u"], "bound_tau": sim["bound_tau"]}, f"run.mcap alone: {got}; zflock sim {sim}"


def test_a_lost_world_ends_the_recording_after_run_timeout_not_before_and_a_returning_world_is_recorded_on(tmp_path):
    """The recorder sees the world's token (a test session stands in for the world) go, come back
    within run_timeout (the recording goes on: what it says then is in the same file), and go for
    good: the recorder finishes the file run_timeout after that, not before, and exits
    WORLD_LOST_EXIT; the file is complete (summary, index, every message readable by the ``mcap``
    reader). Mutants killed: a recorder that idles forever, one that ends at the first loss, one
    that times the loss from the first going rather than the last, a file left without summary."""
    run, timeout_s = "lost", 3.0
    scn_path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free", seed=SEED), duration=5.0, run_timeout=timeout_s)
    nodes = _Nodes(tmp_path, run)
    path = tmp_path / "lost.mcap"
    try:
        s = nodes.session
        alive_sub = s.liveliness().declare_subscriber(keys.alive_node(run, "recorder"), history=True)
        world = s.liveliness().declare_token(keys.alive_node(run, "world"))
        rec = nodes.node("recorder", "record", str(scn_path), "--out", str(path))
        until(lambda: alive_sub.try_recv() is not None or rec.poll() is not None, 60, "the recorder's token")
        odom = s.declare_publisher(keys.odom(run, 0), congestion_control=zenoh.CongestionControl.BLOCK)

        def put(tick: int) -> None:
            odom.put(protocol.encode(protocol.Odometry(run=run, tick=tick, t_ns=tick * 10_000_000, id=0, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0)))

        put(1)
        world.undeclare()
        time.sleep(timeout_s / 2)  # the world away for half its timeout: the scenario's wait, not synchronisation
        world = s.liveliness().declare_token(keys.alive_node(run, "world"))
        put(2)  # the returned world's word: in the same file
        time.sleep(timeout_s / 2 + 0.5)  # past run_timeout counted from the first loss
        assert rec.poll() is None, f"the recorder ended while the world was back: rc {rec.poll()}\n{nodes.log('recorder')}"
        world.undeclare()
        gone = time.monotonic()
        rc = rec.wait(timeout=timeout_s + 30)
        took = time.monotonic() - gone
    finally:
        nodes.close()
    assert rc == WORLD_LOST_EXIT, f"rc {rc}\n{nodes.log('recorder')}"
    assert timeout_s - 0.2 <= took <= timeout_s + 10, f"the recorder finished {took:.1f} s after the world went (run_timeout {timeout_s} s)"
    assert not open_recording(path).truncated
    summary, ticks = _summary_and_odom_ticks(path, run)
    assert summary is not None and summary.chunk_indexes, "no summary or chunk index"
    assert ticks == [1, 2], f"odometry ticks in the file: {ticks}"


def test_a_sigkilled_world_ends_the_recording_within_run_timeout_and_the_file_is_complete(tmp_path):
    """A real lockstep run of 3 robots whose world is SIGKILLed at tick ~50, run_timeout 4 s in the
    scenario: the recorder exits WORLD_LOST_EXIT within run_timeout + 15 s of the kill, and not
    before run_timeout; its file has summary and chunk index and the ``mcap`` reader reads every
    odometry up to the kill. Mutants killed: a recorder idling until stopped (the old 42 s), one
    that ends at once on the world's token going, a file finished without summary."""
    run, timeout_s = "wkill", 4.0
    scn_path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free", seed=SEED, robots=3), duration=1000.0, run_timeout=timeout_s)
    path = tmp_path / "run.mcap"
    nodes, world = _run_with_robots(tmp_path, run, scn_path, 3)
    try:
        rec = nodes.node("recorder", "record", "--out", str(path))
        until(lambda: nodes.tick() >= 50 or world.poll() is not None, 120, "the run past tick 50")
        os.kill(world.pid, signal.SIGKILL)
        killed = time.monotonic()
        rc = rec.wait(timeout=timeout_s + 60)
        took = time.monotonic() - killed
    finally:
        nodes.close()
    assert rc == WORLD_LOST_EXIT, f"recorder rc {rc}\n{nodes.log('recorder')}"
    assert timeout_s <= took <= timeout_s + 15, f"the recorder finished {took:.1f} s after the world's SIGKILL (run_timeout {timeout_s} s)"
    opened = open_recording(path)
    assert not opened.truncated, opened.note
    summary, odom_ticks = _summary_and_odom_ticks(path, run)
    assert summary is not None and summary.chunk_indexes and summary.statistics.message_count > 0, "no summary, index or statistics"
    ticks = set(odom_ticks)
    assert set(range(51)) <= ticks, f"odometry ticks missing before the kill: {sorted(set(range(51)) - ticks)[:10]}"
