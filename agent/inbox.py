"""What a robot holds of its neighbours' states between receiving them and deciding: one inbox per timing mode.

Both take validated ``RobotState`` messages (``protocol.Intake`` has checked them), pass them
through the robot's ``Screen`` and hand the brain one state per neighbour; they differ in which states a decision may use (ARCHITECTURE.md,
"Information model"):

- ``LockstepInbox``: the command of tick k uses exactly the neighbours' tick k-1 states.
- ``RealtimeInbox``: the newest state per sender, as long as it is younger than ``stale_after``.

``Screen``: a state the robot could not physically believe (outside the arena, too fast, a jump
from the sender's previous state, a second sender for one id) is a counted drop, per reason and
per sender (``zflock.nodes.plausibility``). ``RxLog`` is what the robot reports of every state it
took in. The radio's faults (``zflock.faults``, applied in ``agent.receive``) come before the
inbox: a state reaches it as the radio delivers it, ``deliver``; in lockstep ``on_air`` first
records that the radio has a sender's state (lost, held or passed), so nobody waits for it.
No I/O, no clock: the node passes the times in.
"""

from __future__ import annotations

from zflock import protocol
from zflock.config import Scenario
from zflock.errors import ProtocolError
from zflock.nodes.plausibility import Plausible, Tracks
from zflock.nodes.runner import Drops


class Screen:
    """What a robot may believe of the states and odometry it receives (plausible, consistent)."""

    def __init__(self, scn: Scenario, drops: Drops) -> None:
        self.drops = drops
        self.plausible = Plausible(scn)
        ar = scn.arena
        self.states = Tracks(ar.v_max, ar.w_max)
        self.odoms = Tracks(ar.v_max, ar.w_max)

    def state(self, msg: protocol.RobotState) -> bool:
        return self._check(msg, self.states, "state")

    def odom(self, msg: protocol.Odometry) -> bool:
        return self._check(msg, self.odoms, "odom")

    def _check(self, msg: protocol.RobotState | protocol.Odometry, tracks: Tracks, kind: str) -> bool:
        try:
            self.plausible.kinematics(msg)
            tracks.check(msg)
        except ProtocolError as exc:
            self.drops.count(f"{kind}_{exc.reason}", str(exc), sender=msg.id)
            return False
        return True


class RxLog:
    """The states taken in since the last command: sender, its tick, age at receipt (wall ns)."""

    def __init__(self) -> None:
        self.senders: list[int] = []
        self.ticks: list[int] = []
        self.age_ns: list[int] = []

    def add(self, msg: protocol.RobotState, now_ns: int) -> None:
        self.senders.append(msg.id)
        self.ticks.append(msg.tick)
        self.age_ns.append(now_ns - msg.sent_ns)

    def flush(self) -> tuple[list[int], list[int], list[int]]:
        out = self.senders, self.ticks, self.age_ns
        self.senders, self.ticks, self.age_ns = [], [], []
        return out


class LockstepInbox:
    """States by tick, then sender. ``None`` marks a state that arrived and the radio lost: the
    robot waiting for that sender's state knows not to wait for it any longer.

    A state the radio delivers late (tick < k - 1 at tick k: delayed, reordered) stands in for its
    sender at the next command only, when that command has no tick k-1 state of it and the late
    one is newer than any state of it a command used before (ARCHITECTURE.md, "Radio faults").
    """

    def __init__(self, drops: Drops, screen: Screen) -> None:
        self.drops = drops
        self.screen = screen
        self.tick = 0  # the robot's current odometry tick
        self.by_tick: dict[int, dict[int, protocol.RobotState | None]] = {}
        self.radio_has: dict[int, set[int]] = {}  # tick -> senders whose state of it the radio took
        self.late: dict[int, protocol.RobotState] = {}  # sender -> newest late state since the last command
        self.used: dict[int, int] = {}  # sender -> newest tick a command used (bounded by the senders)

    def add(self, msg: protocol.RobotState, delivered: bool) -> bool:
        """Hold ``msg`` (or, not ``delivered``, the fact of its loss); False if it was refused (counted)."""
        if abs(msg.tick - self.tick) > 1:  # in lockstep only ticks k-1 and k can be on the wire
            self.drops.count("state_off_tick", f"robot {msg.id} tick {msg.tick} at tick {self.tick}", sender=msg.id)
            return False
        if delivered and not self.screen.state(msg):
            return False
        held = self.by_tick.get(msg.tick)
        if held is None:
            held = self.by_tick[msg.tick] = {}
        elif msg.id in held:  # one robot has one state per tick: a different one is a second sender
            old = held[msg.id]
            if old is not None and _kinematics(old) != _kinematics(msg):
                self.drops.count("state_two_senders", f"robot {msg.id} tick {msg.tick}: two different states", sender=msg.id)
            return False  # the first one stays: the brain's input must not depend on who came last
        held[msg.id] = msg if delivered else None
        return True

    def on_air(self, msg: protocol.RobotState) -> bool:
        """The radio took ``msg`` (to lose, hold or pass on): nobody waits for it now; False if off its tick (counted)."""
        if abs(msg.tick - self.tick) > 1:
            self.drops.count("state_off_tick", f"robot {msg.id} tick {msg.tick} at tick {self.tick}", sender=msg.id)
            return False
        self.radio_has.setdefault(msg.tick, set()).add(msg.id)
        return True

    def deliver(self, msg: protocol.RobotState) -> bool:
        """A state the radio hands over now (its tick is at most ours - 1): on time or late; False if refused."""
        if msg.tick >= self.tick - 1:
            old = self.by_tick.get(msg.tick, {}).get(msg.id)
            if old is not None and _kinematics(old) == _kinematics(msg):
                return True  # a duplicate: taken in, held once
            return self.add(msg, True)
        if not self.screen.state(msg):
            return False
        old = self.late.get(msg.id)
        if old is None or msg.tick > old.tick:
            self.late[msg.id] = msg
        return True

    def heard(self, tick: int, senders: set[int]) -> bool:
        """Has a state (or its loss) of ``tick`` come in from every one of ``senders``?"""
        held = self.by_tick.get(tick, {}).keys()
        return senders <= held or senders <= held | self.radio_has.get(tick, set())  # (the first: no set built)

    def missing(self, tick: int, senders: set[int]) -> list[int]:
        return sorted(senders - self.by_tick.get(tick, {}).keys() - self.radio_has.get(tick, set()))

    def take(self, k: int) -> list[protocol.RobotState]:
        """The tick k-1 states for the command of tick k (none at k = 0), late ones standing in; older ones are stale drops."""
        held = self.by_tick.pop(k - 1, {}) if k > 0 else {}
        for t in [t for t in self.by_tick if t < k]:
            stale = self.by_tick.pop(t)
            self.drops.count("state_stale", f"{len(stale)} states of tick {t} at tick {k}", len(stale))
        if self.radio_has:
            for t in [t for t in self.radio_has if t < k]:
                del self.radio_has[t]
        if self.late:
            late, self.late = self.late, {}
            for j, s in late.items():
                if held.get(j) is None and s.tick > self.used.get(j, -1):
                    held[j] = s
        out = [s for s in held.values() if s is not None]
        used = self.used
        for s in out:
            used[s.id] = s.tick
        return out


def _kinematics(s: protocol.RobotState) -> tuple[float, ...]:
    return (s.x, s.y, s.theta, s.v, s.w)


class RealtimeInbox:
    """The newest state per sender; a state older than ``stale_ns`` of simulated time is forgotten."""

    def __init__(self, drops: Drops, screen: Screen, stale_ns: int) -> None:
        self.drops = drops
        self.screen = screen
        self.stale_ns = stale_ns
        self.t_ns = 0  # the robot's current odometry time
        self.latest: dict[int, protocol.RobotState] = {}

    def add(self, msg: protocol.RobotState, delivered: bool) -> bool:
        """Take ``msg`` if it is the newest of its sender; False if it was refused (counted)."""
        if msg.t_ns - self.t_ns > self.stale_ns:
            self.drops.count("state_future", f"robot {msg.id} at t_ns {msg.t_ns}, we are at {self.t_ns}", sender=msg.id)
            return False
        if delivered and not self.screen.state(msg):
            return False
        old = self.latest.get(msg.id)
        if delivered and (old is None or msg.tick >= old.tick):
            self.latest[msg.id] = msg
        return True

    def deliver(self, msg: protocol.RobotState) -> bool:
        return self.add(msg, True)

    def take(self, t_ns: int) -> list[protocol.RobotState]:
        """The states young enough at ``t_ns``; the rest leave the table (which also bounds it)."""
        fresh = []
        for j in list(self.latest):
            s = self.latest[j]
            if t_ns - s.t_ns > self.stale_ns:
                del self.latest[j]
            else:
                fresh.append(s)
        return fresh
