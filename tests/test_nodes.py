"""Node message handling with real Zenoh sessions in this process (two peers on loopback) and a real
recorder process: hostile input is counted and dropped, never a crash, and the lockstep robot uses
exactly the tick k-1 states."""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
import time

import msgspec
import pytest
import zenoh

from zflock import keys, protocol
from zflock.agent.brain import Brain
from zflock.agent.node import Robot
from zflock.config import load_scenario
from zflock.layouts import initial_state
from zflock.nodes import spec
from zflock.nodes.runner import Drops, Node, StopSignals
from zflock.recording import INVALID_TOPIC_LEAF, open_recording
from zflock.world.node import World

RUN = "nodetest"
LOG = logging.getLogger("test_nodes")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _peer(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", f'["{listen}"]')
    if connect:
        c.insert_json5("connect/endpoints", f'["{connect}"]')
    return c


@pytest.fixture
def peers():
    """Two directly connected peer sessions: (node side, test side)."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(_peer(listen=ep)) as a, zenoh.open(_peer(connect=ep)) as b:
        yield a, b


def _until(cond, timeout_s: float = 5.0, step=None, what: str = "") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        if step:
            step()
        time.sleep(0.005)


def _state(i: int, tick: int, st, run: str = RUN) -> protocol.RobotState:
    return protocol.RobotState(
        run=run, tick=tick, t_ns=round(tick * 0.01 * 1e9), id=i, x=float(st.x[i]), y=float(st.y[i]),
        theta=float(st.theta[i]), v=float(st.v[i]), w=float(st.w[i]), sent_ns=time.time_ns(),
    )


def _odom(i: int, tick: int, st) -> protocol.Odometry:
    return protocol.Odometry(
        run=RUN, tick=tick, t_ns=round(tick * 0.01 * 1e9), id=i, x=float(st.x[i]), y=float(st.y[i]),
        theta=float(st.theta[i]), v=float(st.v[i]), w=float(st.w[i]),
    )


def _robot(session: zenoh.Session, scn, rid: int = 0) -> tuple[Robot, Drops]:
    drops = Drops(LOG)
    node = Node(f"robot{rid}", LOG, StopSignals(signals=()), drops)
    return Robot(session, scn, rid, RUN, node, spec.start_of(initial_state(scn), rid)), drops


def test_robot_counts_hostile_states_and_keeps_working(peers):
    a, b = peers
    scn = load_scenario("paper-free")
    st = initial_state(scn)
    robot, drops = _robot(a, scn)
    robot.tick = robot.inbox.tick = 1
    cell = keys.cell_of(float(st.x[1]), float(st.y[1]), scn.runtime.cell_size)
    good = protocol.encode(_state(1, 0, st))

    def put(payload: bytes, sender: int = 1) -> None:
        b.put(keys.state(RUN, cell, sender), payload)

    # The peers exchange subscriptions asynchronously: send the good state until it is in.
    _until(lambda: 1 in robot.inbox.by_tick.get(0, {}), step=lambda: (put(good), robot.recv.drain_states()), what="a first state")
    hostile = [  # (payload, key's robot id, expected drop reason)
        (b"garbage", 1, "state_malformed"),
        (b"{}", 1, "state_invalid"),
        (b'{"type":"state"}', 1, "state_invalid"),
        (protocol.encode(_state(1, 0, st, run="other")), 1, "state_wrong_run"),
        (good.replace(b'"x":', b'"x":1e999,"_x":'), 1, "state_non_finite"),  # x = inf on the wire (msgspec: number out of range)
        (protocol.encode(_odom(1, 0, st)), 1, "state_wrong_type"),
        (protocol.encode(_state(2, 0, st)), 1, "state_id_mismatch"),  # key says robot 1
        (protocol.encode(_state(0, 0, st)), 0, "state_own_id"),  # someone else claiming our id
        (protocol.encode(msgspec.structs.replace(_state(1, 0, st), id=99)), 99, "state_bad_id"),  # no such robot
        (protocol.encode(msgspec.structs.replace(_state(1, 0, st), tick=2**40)), 1, "state_off_tick"),
        (protocol.encode(_state(1, 5, st)), 1, "state_off_tick"),  # within the run, yet not tick k-1 or k
        # Plausibility (zflock.nodes.plausibility): finite but absurd, a jump, a second sender.
        (protocol.encode(msgspec.structs.replace(_state(1, 0, st), v=1e300, theta=1e300)), 1, "state_implausible"),
        (protocol.encode(msgspec.structs.replace(_state(1, 0, st), x=float(st.x[1]) + 5.0)), 1, "state_jump"),  # tick 0 again, 5 m away
        (protocol.encode(msgspec.structs.replace(_state(1, 0, st), v=float(st.v[1]) + 0.1)), 1, "state_two_senders"),  # tick 0 again, other v
    ]
    for payload, sender, _ in hostile:
        put(payload, sender)
    want: dict[str, int] = {}
    for *_, reason in hostile:
        want[reason] = want.get(reason, 0) + 1
    _until(lambda: all(drops.counters.get(k, 0) >= n for k, n in want.items()), step=robot.recv.drain_states,
           what=f"drop counters {want}, have {drops.counters}")
    assert {k: drops.counters.get(k, 0) for k in want} == want, drops.counters
    put(protocol.encode(_state(1, 1, st)))
    _until(lambda: 1 in robot.inbox.by_tick.get(1, {}), step=robot.recv.drain_states, what="a valid state after the hostile ones")


def test_lockstep_robot_uses_exactly_the_previous_ticks_states(peers):
    a, b = peers
    scn = load_scenario("paper-free")
    st = initial_state(scn)
    robot, _drops = _robot(a, scn)
    cmds = b.declare_subscriber(keys.cmd(RUN, 0), zenoh.handlers.FifoChannel(64))
    senders = [1, 2, 3, 4, 14]  # within R of robot 0 on the paper's circle (robot 5 is 10.2 m away)

    def put_states(tick: int) -> None:
        for i in senders:
            cell = keys.cell_of(float(st.x[i]), float(st.y[i]), scn.runtime.cell_size)
            b.put(keys.state(RUN, cell, i), protocol.encode(_state(i, tick, st)))

    robot.tick = robot.inbox.tick = 1
    _until(lambda: robot.inbox.heard(0, set(senders)), step=lambda: (put_states(0), robot.recv.drain_states()),
           what=f"tick-0 states of robots {senders}")
    put_states(1)  # a neighbour already at tick 1: must wait for tick 2
    _until(lambda: robot.inbox.heard(1, set(senders)), step=robot.recv.drain_states, what="tick-1 states")
    odom = _odom(0, 1, st)
    robot.lockstep_tick(odom)
    cmd = _recv(cmds)
    expected = Brain(0, scn).decide(odom, [_state(i, 0, st) for i in senders], [])
    assert (cmd.u, cmd.tau, cmd.neighbours) == (expected.u, expected.tau, expected.neighbours), (cmd, expected)
    assert set(cmd.neighbour_ticks) <= {0}, f"tick-1 command used states of ticks {cmd.neighbour_ticks}"
    assert cmd.neighbours, f"robots {senders} are within range of robot 0 on the paper's circles"
    assert set(cmd.rx_senders) == set(senders) and set(cmd.rx_sender_ticks) == {0, 1}, cmd
    assert len(cmd.rx_age_ns) == len(cmd.rx_senders) and min(cmd.rx_age_ns) >= 0, cmd
    assert robot.inbox.by_tick.get(1), "the early tick-1 states must be kept for tick 2"


def _recv(sub, timeout_s: float = 5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return protocol.decoder().decode(s.payload.to_bytes())
        time.sleep(0.002)
    raise AssertionError("no message")


def test_a_world_killed_while_publishing_a_tick_has_saved_that_tick(peers, tmp_path):
    """The checkpoint holds tick k before any robot can see odometry k. A world that dies after its
    first odometry put must resume at k (robots that saw k resend their command; the others take k
    as new), not at k - 1, which a robot already at k drops as stale (the run then stalls for
    robot_timeout and brakes it). Kills: the checkpoint written after the puts (as before)."""
    from zflock.world import checkpoint

    a, _b = peers
    scn = load_scenario("paper-free")
    path = tmp_path / "world.ckpt"
    world = World(a, scn, RUN, Node("world", LOG, StopSignals(signals=()), Drops(LOG)), path)

    class Killed(Exception):
        pass

    class DiesOnPut:
        def put(self, payload: bytes) -> None:
            raise Killed  # the process ends here, with robot 0's odometry on the wire

    world._set_tick(7)
    world.odom_pub[0] = DiesOnPut()
    with pytest.raises(Killed):
        world.publish_tick()
    got = checkpoint.read(path, RUN, scn, scn.ticks)[0]
    world.finish("aborted", "test over")
    assert got == 7, f"a world killed publishing tick 7 resumes at tick {got}"


def test_world_counts_hostile_commands(peers):
    a, b = peers
    scn = load_scenario("paper-free")
    drops = Drops(LOG)
    world = World(a, scn, RUN, Node("world", LOG, StopSignals(signals=()), drops))
    good = protocol.encode(protocol.Command(run=RUN, tick=0, t_ns=0, id=3, u=0.1, tau=0.2))
    taken: list[protocol.Command] = []

    def pump() -> None:
        while (s := world.cmd_sub.try_recv()) is not None:
            m = world.take(s)
            if m is not None:
                taken.append(m)

    _until(lambda: taken, step=lambda: (b.put(keys.cmd(RUN, 3), good), pump()), what="a first command")
    hostile = [
        (3, b"\xff\xfe", "cmd_malformed"),
        (3, good.replace(b'"u":0.1', b'"u":1e999'), "cmd_non_finite"),
        (3, good.replace(RUN.encode(), b"elsewhere"), "cmd_wrong_run"),
        (99, protocol.encode(protocol.Command(run=RUN, tick=0, t_ns=0, id=99, u=0, tau=0)), "cmd_bad_id"),  # id >= N
        (3, protocol.encode(protocol.Command(run=RUN, tick=0, t_ns=0, id=4, u=0, tau=0)), "cmd_id_mismatch"),
        (3, protocol.encode(protocol.Graph(run=RUN, tick=0, t_ns=0)), "cmd_wrong_type"),
        (3, good.replace(b'"neighbours":[]', b'"neighbours":[1]'), "cmd_inconsistent"),  # lists of unequal length
    ]
    n_before = len(taken)
    for rid, payload, _ in hostile:
        b.put(keys.cmd(RUN, rid), payload)
    want: dict[str, int] = {}
    for *_, reason in hostile:
        want[reason] = want.get(reason, 0) + 1
    _until(lambda: all(drops.counters.get(k, 0) >= n for k, n in want.items()), step=pump, what=f"{want}, have {drops.counters}")
    assert {k: drops.counters[k] for k in want} == want, drops.counters
    assert len(taken) - n_before <= 1, "no hostile command may be taken (one extra good one may still arrive)"
    world.finish("aborted", "test over")


def test_recorder_process_keeps_hostile_samples_apart(tmp_path):
    """A real `zflock record` process (peer, listening): valid messages recorded, invalid ones kept raw and counted."""
    ep = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp_path / "rec.mcap"
    log = open(tmp_path / "rec.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "zflock.tools.cli", "record", "paper-free", "--run", RUN, "--out", str(out), "-m", "peer", "-l", ep],
        stdout=log, stderr=subprocess.STDOUT,
    )
    try:
        with zenoh.open(_peer(connect=ep)) as s:
            alive = s.liveliness().declare_subscriber(keys.alive_node(RUN, "recorder"), zenoh.handlers.FifoChannel(8), history=True)
            _until(lambda: alive.try_recv() is not None, timeout_s=30, what="the recorder's liveliness token")
            # The run's own tick count, and "done" at its end: the recorder ends only on a status the world can have sent.
            ticks = load_scenario("paper-free").ticks
            status = lambda state, tick=0: protocol.encode(
                protocol.WorldStatus(run=RUN, tick=tick, t_ns=round(tick * 0.01 * 1e9), state=state, ticks=ticks)
            )
            s.put(keys.status(RUN), status("waiting"))
            bad = [b"not json", b'{"type":"odom"}', protocol.encode(protocol.Odometry(run=RUN, tick=0, t_ns=0, id=500, x=0, y=0, theta=0, v=0, w=0))]
            for p in bad:
                s.put(keys.odom(RUN, 1), p)
            s.put(keys.odom(RUN, 1), protocol.encode(protocol.Odometry(run=RUN, tick=0, t_ns=0, id=1, x=1, y=2, theta=0, v=0, w=0)))
            s.put(keys.status(RUN), status("done", ticks))
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, (tmp_path / "rec.log").read_text()
    rec = open_recording(out)
    assert not rec.truncated, rec.note
    topics = [t for t, *_ in rec.messages()]
    invalid = f"{keys.run_prefix(RUN)}/{INVALID_TOPIC_LEAF}"
    assert topics.count(invalid) == len(bad), f"invalid samples kept: {topics.count(invalid)} of {len(bad)}"
    assert topics.count(keys.channel(keys.odom(RUN, 1))) == 1, topics
    assert topics.count(keys.status(RUN)) == 2, topics


def test_the_scenario_service_answers_what_the_world_runs(peers):
    """``spec.serve`` on one session, ``spec.fetch`` on another: the scenario back equal, robot I's
    current state with ``?id=I``, a bad id refused and counted, and no world is a clear error."""
    from zflock.errors import LaunchError

    a, b = peers
    scn = load_scenario("paper-obstacle", seed=7, duration=3.0)
    now = initial_state(scn)._replace(x=initial_state(scn).x + 100.0)  # "the body moved": not X_0
    server_drops, client_drops = Drops(LOG), Drops(LOG)
    q = spec.serve(a, RUN, scn, lambda: now, server_drops)
    stop = StopSignals(signals=())  # the flag without taking over the test process's signals
    try:
        got, start = spec.fetch(b, RUN, robot=4, timeout_s=10, stop=stop, drops=client_drops)
        assert got == scn, "the scenario came back different"
        assert start == spec.start_of(now, 4) and start.x == now.x[4], start
        got, none = spec.fetch(b, RUN, robot=None, timeout_s=10, stop=stop, drops=client_drops)
        assert got == scn and none is None
        replies = list(b.get(keys.scenario(RUN) + "?id=99", timeout=5))
        assert replies and replies[0].err is not None, "a robot id outside the flock must be refused"
        assert server_drops.counters.get("spec_bad_id") == 1, server_drops.counters
    finally:
        q.undeclare()
    t0 = time.monotonic()
    with pytest.raises(LaunchError, match="no world of run"):
        spec.fetch(b, "nobody-here", robot=0, timeout_s=0.5, stop=stop, drops=client_drops)
    assert time.monotonic() - t0 < 5, "fetch must give up at its timeout"


def test_lockstep_robot_rejoins_ahead_only_after_a_real_gap_with_the_world_there(peers):
    """A robot at tick 5 offered odometry of tick 500 (its world went on across a partition): refused
    while odometry flowed a moment ago, refused without the world's token, never taken from the past;
    taken once both hold, with the graph and expectations forgotten. Mutants killed: a jump taken
    without a gap, without the world's token (a stranger's odometry), a past tick taken, Brain.reset
    or the rejoin count left out."""
    a, b = peers
    scn = load_scenario("paper-free")
    st = initial_state(scn)
    robot, drops = _robot(a, scn)
    robot.tick, robot.counters["ticks"] = 5, 6
    robot.brain.edges, robot.brain.started, robot.expected = {1, 2}, True, {1, 2}
    now = time.monotonic()
    robot.odom_at = now - 0.1
    assert robot.lockstep_takes(_odom(0, 6, st), now), "the next tick is always taken"
    ahead = _odom(0, 500, st)
    assert not robot.lockstep_takes(ahead, now), "no gap: a jump ahead is no world's"
    robot.odom_at = now - 3.0  # > REJOIN_GAP_S without odometry
    assert not robot.lockstep_takes(ahead, now), "a gap, but no world token: refused"
    assert drops.counters["odom_off_window"] == 2, drops.counters
    token = b.liveliness().declare_token(keys.alive_node(RUN, "world"))
    try:
        _until(robot.world_present, 5.0, what="the world's token seen by the robot")
        robot._asked_at = -1e9  # one question a second: the last one was just now
        assert not robot.lockstep_takes(_odom(0, 3, st), now), "odometry from the past is never taken"
        assert drops.counters["odom_stale"] == 1, drops.counters
        robot._asked_at = -1e9
        assert robot.lockstep_takes(ahead, now), "a real gap with the world there: rejoin"
    finally:
        token.undeclare()
    assert robot.counters["rejoins"] == 1 and robot.odom_at == now, robot.counters
    assert (robot.brain.edges, robot.brain.started, robot.expected) == (set(), False, set()), "the old graph is no one's now"
    robot.close()
