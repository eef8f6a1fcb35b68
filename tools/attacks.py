"""Issue 9's attacks as an outsider on the run's router performs them (``zflock attack`` runs them).

``Outsider`` is a Zenoh session that watches the run (odometry, status) and puts what it likes;
each attack function takes one and returns how many messages (or tokens) it sent, bounded in
count and in ATTACK_S wall seconds. Loopback only: the router is the one ``zflock attack`` starts.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from zflock import keys, protocol
from zflock.config import Scenario

START_TICK = 300  # attack once the flock is under way (lockstep tick)
ATTACK_S = 6.0  # every attack ends within this many wall seconds


@dataclass
class Attack:
    name: str
    what: str
    reasons: tuple[str, ...]  # counter names (suffixes) that say it was refused or detected
    fn: Callable[[Outsider], int]
    one_short: bool = False  # run with the last robot not started (the ghost takes its place), attack at once
    # A robot is not running (killed, never started): the world brakes its body to rest and the
    # analysis leaves it out of the flock's goals while braked (its body still counts in d_min).
    # The run must go on and the rest of the flock meet its goals.
    robot_lost: bool = False
    mode: str = "lockstep"


@dataclass
class Outsider:
    """A stranger's plain Zenoh session on the run's router: watches, then puts what it likes."""

    session: zenoh.Session
    run: str
    scn: Scenario
    watcher: zenoh.Session | None = None  # who watches the run (secured: a leaked read-only credential)
    ticks: int = 0
    tick: int = 0
    odom: dict[int, protocol.Odometry] = field(default_factory=dict)
    tokens: list = field(default_factory=list)
    _subs: list = field(default_factory=list)

    def watch(self) -> None:
        dec = protocol.decoder()

        def on_odom(s: zenoh.Sample) -> None:
            m = dec_odom.decode(s.payload.to_bytes())
            self.odom[m.id] = m
            self.tick = max(self.tick, m.tick)

        def on_status(s: zenoh.Sample) -> None:
            m = dec.decode(s.payload.to_bytes())
            self.ticks = m.ticks

        dec_odom = protocol.decoder(protocol.Odometry)
        eyes = self.watcher or self.session
        self._subs.append(eyes.declare_subscriber(keys.odom(self.run, "*"), on_odom))
        self._subs.append(eyes.declare_subscriber(keys.status(self.run), on_status))

    def put(self, key: str, payload: bytes | protocol.Message) -> None:
        self.session.put(key, payload if isinstance(payload, bytes) else protocol.encode(payload))

    def ticking(self, count: int, every_s: float = 0.0):
        """Yield each new tick, up to ``count`` of them and for ATTACK_S at most."""
        seen, last, deadline = 0, self.tick, time.monotonic() + ATTACK_S
        while seen < count and time.monotonic() < deadline:
            if self.tick != last:
                last = self.tick
                seen += 1
                yield last
            time.sleep(every_s or 0.0005)  # bounded poll of the watched tick


def _state_at(run: str, i: int, o: protocol.Odometry, scn: Scenario, **kw: float) -> tuple[str, protocol.RobotState]:
    s = protocol.RobotState(run=run, tick=o.tick, t_ns=o.t_ns, id=i, x=o.x, y=o.y, theta=o.theta, v=o.v, w=o.w, sent_ns=time.time_ns())
    for k, v in kw.items():
        setattr(s, k, v)
    return keys.state(run, keys.cell_of(s.x, s.y, scn.runtime.cell_size), i), s


def forged_state(o: Outsider) -> int:
    """Robot 3's state, placed 1 m from robot 5, at every tick for a while (issue 9)."""
    n = 0
    for _ in o.ticking(300):
        five = o.odom[5]
        o.put(*_state_at(o.run, 3, five, o.scn, x=five.x + 1.0))
        n += 1
    return n


def absurd_values(o: Outsider) -> int:
    """Robot 3's real position with theta = v = 1e300 (finite: passes decode)."""
    n = 0
    for _ in o.ticking(100):
        o.put(*_state_at(o.run, 3, o.odom[3], o.scn, theta=1e300, v=1e300))
        n += 1
    return n


def hijack_command(o: Outsider) -> int:
    """One command of robot 7 with tick = seq = 2**62, then racing robot 7's own command every tick."""
    big = protocol.Command(run=o.run, tick=2**62, t_ns=0, id=7, u=3.0, tau=3.0, seq=2**62)
    o.put(keys.cmd(o.run, 7), big)
    n = 1
    for k in o.ticking(300):
        o7 = o.odom[7]
        o.put(keys.cmd(o.run, 7), protocol.Command(run=o.run, tick=o7.tick, t_ns=o7.t_ns, id=7, u=3.0, tau=3.0, seq=k))
        n += 1
    return n


def fake_status(o: Outsider) -> int:
    """'done' at the run's last tick, 'aborted' now, and a world token of our own undeclared (a 'world gone')."""
    n = 0
    for k in o.ticking(20, every_s=0.05):
        t_end = round(o.ticks * o.scn.timing.dt * 1e9)
        o.put(keys.status(o.run), protocol.WorldStatus(run=o.run, tick=o.ticks, t_ns=t_end, state="done", ticks=o.ticks))
        o.put(keys.status(o.run), protocol.WorldStatus(run=o.run, tick=k, t_ns=o.odom[0].t_ns, state="aborted", ticks=o.ticks, reason="outsider"))
        n += 2
    ghost = o.session.liveliness().declare_token(keys.alive_node(o.run, "world"))
    time.sleep(0.2)  # let the token spread before its DELETE
    ghost.undeclare()
    return n + 1


def duplicate_token(o: Outsider) -> int:
    """A second token for every robot, then robot 2's process killed: its DELETE never comes."""
    o.tokens = [o.session.liveliness().declare_token(keys.alive_robot(o.run, i)) for i in range(o.scn.robots)]
    time.sleep(0.5)
    for pid in _pids_of(o.run, "--id", "2"):
        os.kill(pid, signal.SIGKILL)
    return len(o.tokens)


def ghost_token(o: Outsider) -> int:
    """The token of a robot that is not running (the run starts one robot short: the ghost fills in)."""
    o.tokens = [o.session.liveliness().declare_token(keys.alive_robot(o.run, o.scn.robots - 1))]
    return 1


def large_payloads(o: Outsider) -> int:
    """Two 10 MB payloads, then twenty of 1 MB, on robot 7's command and robot 3's state cell (BLOCK: delivered)."""
    n = 0
    for size, count in ((10 << 20, 2), (1 << 20, 20)):
        big = b'{"type":"cmd",' + b" " * size + b"}"
        for _ in o.ticking(count, every_s=0.05):
            three = o.odom[3]
            for key in (keys.cmd(o.run, 7), keys.state(o.run, keys.cell_of(three.x, three.y, o.scn.runtime.cell_size), 3)):
                o.session.put(key, big, congestion_control=zenoh.CongestionControl.BLOCK)
                n += 1
    return n


def flood(o: Outsider) -> int:
    """10,000 msg/s for 2 s on command and state keys: stale commands, states of another run, garbage."""
    n, t0 = 0, time.monotonic()
    cell = keys.state(o.run, keys.cell_of(o.odom[3].x, o.odom[3].y, o.scn.runtime.cell_size), 3)
    stale = protocol.encode(protocol.Command(run=o.run, tick=1, t_ns=10_000_000, id=7, u=0.0, tau=0.0, seq=1))
    other = protocol.encode(protocol.RobotState(run="other", tick=1, t_ns=0, id=3, x=0, y=0, theta=0, v=0, w=0))
    while n < 20_000 and time.monotonic() - t0 < ATTACK_S:
        for _ in range(50):
            o.put(keys.cmd(o.run, 7), stale)
            o.put(cell, other)
            o.put(keys.cmd(o.run, n % o.scn.robots), b"garbage")
            n += 3
        pause = t0 + n / 10_000 - time.monotonic()
        if pause > 0:
            time.sleep(pause)  # pace: 10,000 messages per second
    return n


ATTACKS = [
    Attack("forged-state", "robot 3's state 1 m from robot 5, every tick", ("state_jump", "state_two_senders"), forged_state),
    Attack("absurd-values", "robot 3 with theta = v = 1e300", ("state_implausible",), absurd_values),
    Attack("hijack-command", "robot 7: tick = seq = 2**62, then racing its command", ("cmd_implausible", "cmd_two_senders"), hijack_command),
    Attack("hijack-command-rt", "the same against a realtime run", ("cmd_implausible", "cmd_seq_jump", "cmd_two_senders"), hijack_command, mode="realtime"),
    Attack("fake-status", "'done', 'aborted', a world token undeclared", ("status_implausible", "status_unconfirmed", "status_contradicted"), fake_status),
    Attack("duplicate-token", "a second token per robot, then robot 2 killed", ("robot_timeout",), duplicate_token, robot_lost=True),
    Attack("ghost-token", "the token of a robot that is not running", ("robot_timeout",), ghost_token, one_short=True, robot_lost=True),
    Attack("large-payloads", "2 payloads of 10 MB, 20 of 1 MB (command, state)", ("cmd_too_large", "state_too_large"), large_payloads),
    Attack("flood", "10,000 msg/s for 2 s (stale, other run, garbage)", ("cmd_stale", "cmd_malformed", "state_wrong_run"), flood),
]


def _pids_of(run: str, *words: str) -> list[int]:
    """Processes whose command line has the run id and ``words`` in a row (robot 2: ``--id 2``)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        joined = "\0".join(argv)
        if run in argv and "\0".join(words) in joined:
            out.append(int(d.name))
    return out
