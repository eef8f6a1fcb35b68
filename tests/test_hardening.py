"""Hardening that holds without --secure: the pure checks a stranger's messages meet, one rule at a time.

Each test builds the honest message, shows it passes, then breaks one thing the way an attacker
on the router would (issue 9) and asserts the refusal's reason; the inputs are in the messages.
The node-level wiring (counted per reason and per sender, a run that goes on) is in
tests/test_nodes.py and tests/test_attacks.py.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
from helpers import alive, children_of, cmdline, processes_mentioning

from zflock import keys, protocol
from zflock.agent.ending import Ending
from zflock.agent.inbox import LockstepInbox, Screen
from zflock.config import load_scenario, parse_scenario
from zflock.errors import LaunchError, ProtocolError, ScenarioError
from zflock.layouts import initial_state
from zflock.nodes.plausibility import CommandGate, Plausible, Tracks, claimed_robot, consistent
from zflock.nodes.runner import Drops
from zflock.tools.launcher import BASE_RSS_MB, ROBOT_RSS_MB, check_memory, mem_available_mb
from zflock.world.members import Members, barrier_take

RUN = "hard"
LOG = logging.getLogger("test_hardening")
SCN = load_scenario("paper-free")
DT_NS = round(SCN.timing.dt * 1e9)


def _state(i: int = 3, tick: int = 10, **kw) -> protocol.RobotState:
    st = initial_state(SCN)
    base = dict(run=RUN, tick=tick, t_ns=tick * DT_NS, id=i, x=float(st.x[i]), y=float(st.y[i]), theta=float(st.theta[i]), v=float(st.v[i]), w=0.1)
    return protocol.RobotState(**{**base, **kw})


def _cmd(i: int = 7, tick: int = 10, **kw) -> protocol.Command:
    base = dict(run=RUN, tick=tick, t_ns=tick * DT_NS, id=i, u=0.5, tau=-0.2, neighbours=[1, 2], neighbour_ticks=[tick - 1] * 2, seq=tick)
    return protocol.Command(**{**base, **kw})


def _reason(fn, *a) -> str | None:
    try:
        fn(*a)
    except ProtocolError as exc:
        return exc.reason
    return None


# --------------------------------------------------------------------------- stateless plausibility


@pytest.mark.parametrize(
    "change, reason",
    [
        ({}, None),
        ({"theta": 1e300, "v": 1e300}, "implausible"),  # the absurd finite values
        ({"v": SCN.arena.v_max * 1.01}, "implausible"),
        ({"w": -SCN.arena.w_max * 1.01}, "implausible"),
        ({"x": SCN.arena.half_size + 1}, "implausible"),
        ({"y": -SCN.arena.half_size - 1}, "implausible"),
        ({"theta": 500.0}, "implausible"),  # more than w_max allows by t = 0.1 s
        ({"tick": 2**62, "t_ns": 0}, "implausible"),  # beyond the run
        ({"tick": SCN.ticks + 1, "t_ns": (SCN.ticks + 1) * DT_NS}, "implausible"),
        ({"t_ns": 10 * DT_NS + 5_000_000}, "implausible"),  # not the time of its tick
    ],
)
def test_kinematics_outside_the_robots_limits_are_refused(change, reason):
    msg = _state(**change)
    assert _reason(Plausible(SCN).kinematics, msg) == reason, f"{change}: expected {reason}"


@pytest.mark.parametrize(
    "change, reason",
    [
        ({}, None),
        ({"u": 1e300}, "implausible"),
        ({"tau": -SCN.arena.cmd_max * 2}, "implausible"),
        ({"tick": 2**62, "seq": 2**62, "t_ns": 0}, "implausible"),  # the hijack: no such tick in the run
        ({"tick": SCN.ticks, "t_ns": SCN.ticks * DT_NS}, "implausible"),  # the last command is of tick ticks-1
        ({"neighbours": [7, 1], "neighbour_ticks": [9, 9]}, "implausible"),  # itself as neighbour
        ({"neighbours": [SCN.robots], "neighbour_ticks": [9]}, "implausible"),
    ],
)
def test_commands_a_robot_cannot_have_computed_are_refused(change, reason):
    assert _reason(Plausible(SCN).command, _cmd(**change)) == reason, f"{change}: expected {reason}"


def test_a_status_must_have_the_runs_tick_count():
    p = Plausible(SCN)
    ok = protocol.WorldStatus(run=RUN, tick=SCN.ticks, t_ns=SCN.ticks * DT_NS, state="done", ticks=SCN.ticks)
    assert _reason(p.status, ok) is None
    assert _reason(p.status, msgspec.structs.replace(ok, ticks=10)) == "implausible"
    assert _reason(p.status, msgspec.structs.replace(ok, tick=SCN.ticks + 1, t_ns=(SCN.ticks + 1) * DT_NS)) == "implausible"


def test_the_sender_a_refusal_is_counted_for_is_the_keys_robot_if_it_is_one():
    assert claimed_robot(keys.cmd(RUN, 7), 15) == 7
    assert claimed_robot(keys.state(RUN, (0, -1), 3), 15) == 3
    assert claimed_robot(keys.cmd(RUN, 70), 15) is None, "no such robot: no per-sender counter to blow up"
    assert claimed_robot("zflock/x/garbage", 15) is None
    assert claimed_robot(keys.status(RUN), 15) is None


# --------------------------------------------------------------------------- consistency with the previous state


def test_a_state_farther_than_v_max_dt_from_the_senders_last_is_a_jump():
    v_max = SCN.arena.v_max
    prev = _state(tick=10)
    near = _state(tick=11, x=prev.x + 0.99 * v_max * SCN.timing.dt)
    far = _state(tick=11, x=prev.x + 1.01 * v_max * SCN.timing.dt)
    assert consistent(prev, near, v_max, SCN.arena.w_max) and not consistent(prev, far, v_max, SCN.arena.w_max), (prev, near, far)
    spin = _state(tick=11, theta=prev.theta + 1.01 * SCN.arena.w_max * SCN.timing.dt)
    assert not consistent(prev, spin, v_max, SCN.arena.w_max), "a turn faster than w_max is a jump too"


def test_tracks_refuse_a_forged_neighbour_and_detect_a_second_sender():
    """The issue's attack: robot 3's state forged 1 m from robot 5. Its real stream goes on."""
    tr = Tracks(SCN.arena.v_max, SCN.arena.w_max)
    real = [_state(3, k, x=-2.0 + 0.01 * k) for k in range(10, 20)]
    st = initial_state(SCN)
    forged = [_state(3, k, x=float(st.x[5]) + 1.0, y=float(st.y[5])) for k in range(12, 20)]
    reasons = []
    tr.check(real[0])
    tr.check(real[1])
    for r, f in zip(real[2:], forged):
        reasons.append(_reason(tr.check, f))
        assert _reason(tr.check, r) is None, f"robot 3's own state at tick {r.tick} refused after forgeries {reasons}"
    assert reasons[0] == "jump" and set(reasons[1:]) == {"two_senders"}, reasons
    assert tr.believed[3] == real[-1], "what is believed of robot 3 is its real state"


def test_tracks_follow_the_stream_that_goes_on_when_the_believed_one_was_the_lie():
    tr = Tracks(SCN.arena.v_max, SCN.arena.w_max, resync_s=0.05)
    lie = _state(3, 0, x=100.0)
    tr.check(lie)  # a stranger's state came first
    real = [_state(3, k, x=0.0) for k in range(1, 12)]
    got = [_reason(tr.check, s) for s in real]
    assert got[0] == "jump" and got[-1] is None and tr.believed[3] == real[-1], got


# --------------------------------------------------------------------------- the inbox: one state per sender and tick


def test_lockstep_inbox_keeps_the_first_state_of_a_tick_and_reports_a_second_sender():
    drops = Drops(LOG)
    inbox = LockstepInbox(drops, Screen(SCN, drops))
    inbox.tick = 11
    first = _state(3, 10)
    assert inbox.add(first, True)
    other = _state(3, 10, v=first.v + 0.01)  # consistent with the first, yet a different state for (3, 10)
    assert not inbox.add(other, True)
    assert inbox.take(11) == [first], "the brain must see the first state, never the later one"
    assert drops.counters == {"state_two_senders": 1, "state_two_senders.robot3": 1}, drops.counters
    assert not inbox.add(_state(4, 10, v=1e300), True)
    assert drops.counters.get("state_implausible.robot4") == 1, drops.counters


# --------------------------------------------------------------------------- realtime command window


def test_a_command_of_tick_2_62_never_wins_and_the_robots_own_go_on():
    gate = CommandGate(window=50, seq_per_s=50.0)
    now = 100.0
    assert _reason(gate.admit, _cmd(tick=10, seq=20), 10, now) is None
    assert _reason(gate.admit, _cmd(tick=2**62, seq=2**62), 10, now) == "off_window"
    assert _reason(gate.admit, _cmd(tick=10, seq=2**62), 10, now) == "seq_jump"
    assert _reason(gate.admit, _cmd(tick=10, seq=21), 10, now + 0.02) is None, "the robot's next command"
    assert _reason(gate.admit, _cmd(tick=11, seq=22), 10, now) == "off_window", "ahead of the world's tick"
    assert _reason(gate.admit, _cmd(tick=9, seq=30), 10, now) == "out_of_order"
    assert _reason(gate.admit, _cmd(tick=10, seq=21, u=9.0), 10, now) == "two_senders"
    assert _reason(gate.admit, _cmd(tick=10, seq=21), 10, now) == "duplicate"
    assert _reason(gate.admit, _cmd(tick=60, seq=21 + 2 * 50 * 10), 60, now + 10) is None, "seq may grow at the control rate"
    assert _reason(gate.admit, _cmd(tick=70, seq=0), 70, now + 11) is None, "a restarted robot counts from 0 again"
    assert _reason(gate.admit, _cmd(tick=5, seq=1), 70, now + 11) == "off_window", "older than the window"


# --------------------------------------------------------------------------- lockstep barrier


def test_barrier_applies_neither_of_two_commands_for_one_robot_and_tick():
    drops = Drops(LOG)
    cmds: dict = {}
    conflicts: set = set()
    tokens = {3, 7}
    assert barrier_take(_cmd(7, 10, u=9.0), 10, tokens, cmds, conflicts, {}, drops)  # a stranger first
    assert not barrier_take(_cmd(7, 10), 10, tokens, cmds, conflicts, {}, drops)  # then robot 7 itself
    assert conflicts == {7} and drops.counters.get("cmd_two_senders.robot7") == 1, (conflicts, drops.counters)
    assert not barrier_take(_cmd(7, 10, u=9.0), 10, tokens, cmds, conflicts, {}, drops)
    assert not barrier_take(_cmd(9, 10, neighbours=[], neighbour_ticks=[]), 10, tokens, cmds, conflicts, {}, drops)
    assert drops.counters.get("cmd_not_alive.robot9") == 1, drops.counters
    # Too late for the barrier, different from what was applied: a second sender seen afterwards.
    assert barrier_take(_cmd(3, 9, u=1.0), 10, tokens, {}, set(), {3: _cmd(3, 9)}, drops)
    assert drops.counters.get("cmd_two_senders.robot3") == 1, drops.counters


def test_a_token_is_a_robot_only_once_it_has_commanded():
    m = Members()
    tokens = {0, 1, 2}
    assert m.waiting(0, tokens) == {0, 1, 2}, "tick 0 waits for every token"
    m.commanded(0)
    m.commanded(1)
    m.time_out({2})  # a ghost token: never commands
    assert m.waiting(1, tokens) == {0, 1} and m.alive(tokens, running=True) == [0, 1]
    tokens.add(5)  # a token appears mid-run (a ghost or a restarted robot): not waited for ...
    assert m.waiting(7, tokens) == {0, 1}
    assert m.commanded(5) and m.waiting(8, tokens) == {0, 1, 5}, "... until it commands"
    m.gone(1)
    assert m.waiting(9, tokens - {1}) == {0, 5}
    assert m.alive(tokens, running=False) == sorted(tokens), "before the start every token is listed"


# --------------------------------------------------------------------------- the run's end


def _status(state: str, tick: int, ticks: int = SCN.ticks) -> protocol.WorldStatus:
    return protocol.WorldStatus(run=RUN, tick=tick, t_ns=tick * DT_NS, state=state, ticks=ticks)


def test_a_robot_ends_only_on_news_the_world_can_have_sent():
    drops = Drops(LOG)
    e = Ending(SCN, drops)
    assert not e.status(_status("done", SCN.ticks), own_tick=120) and not e.finished, "done while we are at tick 120"
    assert not e.status(_status("done", 130, ticks=130), own_tick=129) and not e.finished, "another run's tick count"
    assert not e.status(_status("running", 120), own_tick=120)
    assert e.status(_status("aborted", 120), own_tick=120) and not e.finished and e.to_confirm
    e.confirm(world_present=True, now=0.0)  # a stranger's abort: the world's token is still there
    assert not e.finished and drops.counters.get("status_unconfirmed") == 1, drops.counters
    e.world_gone()
    e.confirm(world_present=False, now=1.0)  # a world gone is waited out (run_timeout), not believed at once
    assert e.waiting and not e.finished, (e.waiting, e.finished)
    e.expire(1.0 + SCN.runtime.run_timeout * 0.99)
    assert not e.finished, e.finished
    e.expire(1.0 + SCN.runtime.run_timeout)
    assert e.finished == "world gone", e.finished
    e2 = Ending(SCN, drops)
    assert e2.status(_status("done", SCN.ticks), own_tick=SCN.ticks - 1) and e2.finished == "world done"
    assert drops.counters.get("status_implausible") == 2, drops.counters


# --------------------------------------------------------------------------- payload size, before decoding


def test_a_payload_longer_than_its_kind_can_be_is_refused_before_decoding():
    intake = protocol.Intake(RUN, 15)
    big = b"{" + b" " * (intake.limits["cmd"]) + b"}"  # not even JSON: the size is checked first
    with pytest.raises(ProtocolError) as info:
        intake.take(keys.cmd(RUN, 7), big)
    assert info.value.reason == "too_large", info.value
    ten_mb = b"x" * (10 << 20)
    for key in (keys.state(RUN, (0, 0), 3), keys.odom(RUN, 3), keys.status(RUN), keys.health(RUN, "robot3"), keys.graph(RUN)):
        with pytest.raises(ProtocolError) as info:
            intake.take(key, ten_mb)
        assert info.value.reason == "too_large", f"{key}: 10 MB gave {info.value.reason}"
    ok = protocol.encode(_cmd(7, 10, neighbours=list(range(8)), neighbour_ticks=[9] * 8))
    assert intake.take(keys.cmd(RUN, 7), ok).id == 7


def test_the_longest_honest_messages_fit_their_limit():
    n = 1000
    intake = protocol.Intake(RUN, n, obstacles=50)
    cmd = _cmd(0, 10**6, neighbours=list(range(1, n)), neighbour_ticks=[10**6 - 1] * (n - 1), t_ns=10**16, seq=10**6)
    assert len(protocol.encode(cmd)) <= intake.limits["cmd"], (len(protocol.encode(cmd)), intake.limits["cmd"])
    src = [i for i in range(n) for _ in range(40)]
    graph = protocol.Graph(run=RUN, tick=10**6, t_ns=10**16, src=src, dst=[(i + 1) % n for i in src])
    assert len(protocol.encode(graph)) <= intake.limits["graph"]
    agent = protocol.ProjectionAgent(obstacle=49, **{f: -1.2345678901234567e-5 for f in protocol._AGENT_FLOATS})
    beta = protocol.ProjectionAgents(run=RUN, tick=10**6, t_ns=10**16, id=n - 1, agents=[agent] * 50)
    assert len(protocol.encode(beta)) <= intake.limits["beta"]


# --------------------------------------------------------------------------- scenarios with absurd finite values


@pytest.mark.parametrize(
    "text, key",
    [
        ('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 1e308\ny = 0.0', "$.init.robot[0].x"),
        ('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 0.0\ny = 0.0\nv = 1e300', "$.init.robot[0].v"),
        ('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 20000.0\ny = 0.0', "init.robot[0].x"),  # outside the arena
        ('[init]\nlayout = "explicit"\n[[init.robot]]\nx = 0.0\ny = 0.0\nv = 25.0', "init.robot[0].v"),  # above v_max
        ("[params]\nR0 = 1e300", "$.params.R0"),
        ("[params]\nU_M = 1e308", "$.params.U_M"),
        ("[[obstacles]]\nx = 1e308\ny = 0.0\nradius = 1.0", "$.obstacles[0].x"),
        ('[init]\nlayout = "circles"\nspeed_range = [0.0, 1e300]', "$.init.speed_range"),
        ("[arena]\nv_max = 1e300", "$.arena.v_max"),
        ("[runtime]\nrobot_timeout = 0.0", "$.runtime.robot_timeout"),
        ("[leader]\nv_r = 1e300", "$.leader.v_r"),
    ],
)
def test_absurd_finite_values_in_a_scenario_are_refused_with_the_key_named(text, key):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, "absurd.toml")
    assert key in str(info.value), f"{text!r}: {key!r} not in {info.value}"


def test_the_arena_and_robot_timeout_round_trip_through_toml():
    from zflock.config import to_toml

    scn = parse_scenario("[arena]\nhalf_size = 50.0\nv_max = 2.0\n[runtime]\nrobot_timeout = 7.5\n")
    again = parse_scenario(to_toml(scn))
    assert again == scn and again.arena.half_size == 50.0 and again.runtime.robot_timeout == 7.5, to_toml(scn)


# --------------------------------------------------------------------------- the launcher's memory check


def test_a_flock_that_does_not_fit_in_memory_is_refused_unless_forced():
    check_memory(10, 10_000.0, force=False)
    check_memory(10, None, force=False)  # the kernel does not say: no refusal
    n = 10_000
    with pytest.raises(LaunchError) as info:
        check_memory(n, 4_000.0, force=False)
    msg = str(info.value)
    assert "10000 robot processes" in msg and "--force" in msg and f"about {int((4000 - BASE_RSS_MB) // ROBOT_RSS_MB)} robots fit" in msg, msg
    check_memory(n, 4_000.0, force=True)
    edge = BASE_RSS_MB + ROBOT_RSS_MB * 20
    check_memory(20, float(edge), force=False)
    with pytest.raises(LaunchError):
        check_memory(21, float(edge), force=False)


def test_mem_available_reads_proc_meminfo(tmp_path: Path):
    f = tmp_path / "meminfo"
    f.write_text("MemTotal:       16000000 kB\nMemFree:  100 kB\nMemAvailable:    2048000 kB\n")
    assert mem_available_mb(f) == 2000.0
    f.write_text("MemTotal: 1 kB\n")
    assert mem_available_mb(f) is None
    assert mem_available_mb(tmp_path / "none") is None
    real = mem_available_mb()
    assert real is None or real > 0


def test_zflock_run_refuses_a_flock_too_big_for_memory_with_a_clear_message(tmp_path: Path):
    r = subprocess.run(
        [sys.executable, "-m", "zflock.tools.cli", "run", "--robots", "1000000", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 2 and "robot processes need about" in r.stderr and "--force" in r.stderr, (r.returncode, r.stderr[-2000:])
    assert not any(tmp_path.iterdir()), "nothing may be started or written for a refused flock"


def test_ctrl_c_while_spawning_stops_the_spawning_and_leaves_nothing(tmp_path: Path):
    """10,000 robots (forced past the memory check): Ctrl-C once a few robots run ends it all promptly."""
    launcher = subprocess.Popen(
        [sys.executable, "-m", "zflock.tools.cli", "run", "--robots", "10000", "--force", "--out", str(tmp_path)],
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "launcher.err", "wb"),
    )
    try:
        deadline = time.monotonic() + 60
        while sum("agent" in cmdline(p) for p in children_of(launcher.pid)) < 5:
            assert time.monotonic() < deadline and launcher.poll() is None, "no robots spawned"
            time.sleep(0.01)  # bounded poll for the spawning to be under way
        run_id = next(iter(tmp_path.iterdir())).name
        launcher.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        rc = launcher.wait(timeout=60)
        took = time.monotonic() - t0
        spawned = len(list((tmp_path / run_id / "logs").glob("robot*.log")))
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    err = (tmp_path / "launcher.err").read_text()[-2000:]
    assert rc == 130, f"rc {rc}: {err}"
    assert took < 30, f"Ctrl-C took {took:.1f} s to end the run ({spawned} robots spawned): {err}"
    assert spawned < 10_000, f"all {spawned} robots were spawned despite Ctrl-C"
    left = [p for p in processes_mentioning(run_id) if alive(p)]
    assert not left, f"processes left after Ctrl-C: {[cmdline(p) for p in left]}"


def test_listening_beyond_loopback_is_named():
    from zflock.zenoh_cli import beyond_loopback

    eps = ["tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447", "tcp/[::1]:7447", "tcp/[::]:7447", "udp/192.168.1.2:7447", "tcp/localhost:7447"]
    assert beyond_loopback(eps) == ["tcp/0.0.0.0:7447", "tcp/[::]:7447", "udp/192.168.1.2:7447"], beyond_loopback(eps)


def test_a_robot_that_goes_after_the_end_has_left_not_died(caplog):
    import zenoh

    from zflock.world.members import Liveness

    live = Liveness(3)
    key = lambda i: keys.alive_robot(RUN, i)
    for i in range(3):
        live.events.put((zenoh.SampleKind.PUT, key(i)))
    live.events.put((zenoh.SampleKind.PUT, keys.alive_robot(RUN, 99)))  # no such robot: ignored
    live.events.put((zenoh.SampleKind.PUT, f"{keys.run_prefix(RUN)}/alive/robot/x9"))
    with caplog.at_level(logging.INFO):
        assert live.apply(LOG) == ({0, 1, 2}, set())
        live.events.put((zenoh.SampleKind.DELETE, key(0)))
        live.apply(LOG)
        live.ended = True
        live.events.put((zenoh.SampleKind.DELETE, key(1)))
        assert live.apply(LOG) == (set(), {1})
    lines = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert ("WARNING", "robot 0 died (liveliness token gone)") in lines and ("INFO", "robot 1 left") in lines, lines
    assert not any("robot 1 died" in m for _, m in lines), lines
