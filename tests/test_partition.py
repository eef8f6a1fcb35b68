"""A network partition longer than the Zenoh lease, healed: the cut-off robots wait and rejoin.

Router, world, recorder and robots 0..3 on host A; robots 4 and 5 on host B (network namespaces
on one bridge, ``zflock.tools.netns.Hosts``). nftables on B drops every packet of its link for longer
than the 10 s lease (PLATFORM.md: the world's token is undeclared at B's robots once it runs
out, and B's robots' tokens at the world), then the rule goes. Lockstep: the world goes on
without 4 and 5; they wait for their world (``agent.ending``, run_timeout), see odometry again
far ahead of theirs, rejoin (``Robot.lockstep_takes``) and command again; nobody exits before
the world's "done". Needs root, iproute2 and nftables, else skips saying so.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import until, write_scenario
from test_hosts import Nodes, hosts  # noqa: F401 - the fixture

from zflock import keys
from zflock.config import load_scenario
from zflock.recording import open_recording

CUT = (4, 5)  # robots on host B
LEASE_S = 10.0  # Zenoh's default lease (PLATFORM.md)


# A watcher on host A: the world's status tick, written to a file (the test runs outside the namespaces).
WATCH = """
import sys, zenoh
from zflock import keys, protocol
from zflock.tools.launcher import client_config
dec = protocol.decoder()
with zenoh.open(client_config(sys.argv[1])) as s:
    sub = s.declare_subscriber(keys.status(sys.argv[2]), zenoh.handlers.FifoChannel(100000))
    while True:
        m = dec.decode(sub.recv().payload.to_bytes())
        with open(sys.argv[3], "a") as f:
            f.write(f"{m.tick} {m.state} {' '.join(map(str, m.alive))}\\n")
"""


def world_ticks(path: Path) -> list[tuple[int, str, set[int]]]:
    """(tick, state, alive) of every status the watcher saw."""
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        tick, state, *alive = line.split()
        out.append((int(tick), state, set(map(int, alive))))
    return out


def _log(folder: Path, name: str) -> str:
    try:
        return (folder / f"{name}.log").read_text(errors="replace")
    except OSError:
        return ""


@pytest.mark.netns
@pytest.mark.timeout(240)
def test_robots_cut_off_longer_than_the_lease_rejoin_and_the_run_ends_done(hosts, tmp_path):  # noqa: F811 - the fixture
    """Mutants killed: a robot that ends on the world's DELETE (the old "world gone" exit), one that
    refuses odometry beyond ODOM_AHEAD for good (it never commands again), a rejoin without a
    real gap or without the world's token (the log says which), odometry from the past taken."""
    if shutil.which("nft") is None:
        pytest.skip("needs nftables (nft) to cut a host off")
    scn = load_scenario("paper-free", robots=6)
    # 30 s simulated = 3000 ticks: the world (130 ticks/s seen here, a few hundred at most) has run
    # a few hundred ticks without 4 and 5 when they are back (lease + reconnect after the cut).
    # robot_timeout 30 s: while the router holds everyone up (BLOCK towards the cut links, until the
    # lease closes them; seen to take 10 s more at load 15) robots 0..3 are slow, not dead.
    path = write_scenario(tmp_path / "free.toml", scn, duration=30.0, robot_timeout=30.0)
    hosts.add("a")
    hosts.add("b")
    ep, mcap, nodes = hosts.endpoint("a"), tmp_path / "run.mcap", Nodes(hosts, tmp_path)
    logs = tmp_path
    try:
        nodes.start("a", "router", "router", "-l", ep)
        until(lambda: "listening on" in _log(logs, "router"), 60, "the router listening")  # clients refuse to start without it
        rec = nodes.start("a", "recorder", "record", "--run", "cut", "-e", ep, "--out", str(mcap))
        robots = {i: nodes.start("b" if i in CUT else "a", f"robot{i}", "agent", "--run", "cut", "--id", str(i), "-e", ep) for i in range(6)}
        world = nodes.start("a", "world", "world", str(path), "--run", "cut", "-e", ep)
        status = tmp_path / "status.txt"
        nodes.procs.append(subprocess.Popen(["ip", "netns", "exec", hosts.ns["a"], sys.executable, "-c", WATCH, ep, "cut", str(status)]))
        until(lambda: "start:" in _log(logs, "world"), 90, "the world's start")
        hosts.cut("b")
        try:
            # The world must have given up on 4 and 5 (the lease) and gone on without them (with
            # BLOCK the router holds everyone up until the lease has closed the cut links).
            until(lambda: all(f"robot {i} died" in _log(logs, "world") for i in CUT), 3 * LEASE_S,
                  f"the world giving up on robots {CUT}; world: {_log(logs, 'world')[-800:]}")
            without = next(t for t, _s, alive in world_ticks(status) if not alive & set(CUT))
            until(lambda: world_ticks(status)[-1][0] > without + 200, 60, f"the world going on without {CUT} from tick {without}")
            gone = {i: p.poll() for i, p in robots.items() if p.poll() is not None}
            assert not gone, f"robots exited while their world was cut off: {gone}; {[_log(logs, f'robot{i}')[-500:] for i in gone]}"
        finally:
            hosts.heal("b")
        assert world.wait(timeout=150) == 0, _log(logs, "world")[-2000:]
        assert rec.wait(timeout=60) == 0, _log(logs, "recorder")[-2000:]
        codes = {i: p.wait(timeout=30) for i, p in robots.items()}
    finally:
        nodes.stop()
    text = {i: _log(logs, f"robot{i}") for i in range(6)}
    assert codes == dict.fromkeys(range(6), 0), f"exit codes {codes}"
    for i in range(6):
        assert re.search(r"exit at tick \d+: world done", text[i]), f"robot {i} did not end on the world's done: {text[i][-800:]}"
    rejoined = {}
    for i in CUT:
        m = re.search(r"rejoining at tick (\d+) after tick (\d+)", text[i])
        assert m, f"robot {i} never rejoined: {text[i][-1500:]}"
        rejoined[i] = int(m.group(1))
        assert int(m.group(1)) > int(m.group(2)) + 2, f"robot {i}: a rejoin must be a jump ahead: {m.group(0)}"
        # (world_wait: 1 if it noticed the loss, by silent_s = robot_timeout + 1 s or the token's DELETE.)
        assert "'rejoins': 1" in text[i], f"robot {i}'s counters: {text[i][-600:]}"
    # (Robot 0 may count a world_wait: a lockstep world stalled by the cut for longer than silent_s.)
    assert "'rejoins': 0" in text[0], f"robot 0 was never cut off: {text[0][-600:]}"
    rec_ = open_recording(mcap)
    assert not rec_.truncated, rec_.note
    cmds: dict[int, list[int]] = {i: [] for i in range(6)}
    for _t, m in rec_.decoded([keys.channel(keys.cmd(rec_.info.run, 0))]):
        cmds[m.id].append(m.tick)
    ticks = round(30.0 / scn.timing.dt)
    for i in CUT:
        after = [k for k in cmds[i] if k >= rejoined[i]]
        # Commanding again from its rejoin to the end: the world waited for it each tick.
        assert after and after[-1] == ticks - 1 and len(after) >= ticks - rejoined[i] - 2, f"robot {i}: {len(after)} commands from tick {rejoined[i]}"
        hole = max(b - a for a, b in zip(cmds[i], cmds[i][1:]))
        assert hole > 100, f"robot {i} commanded all along ({hole}): the cut did not cut"
    world_log = _log(logs, "world")
    for i in CUT:
        assert world_log.count(f"robot {i} alive") >= 2, f"the world did not see robot {i} come back: {world_log[-1500:]}"
