"""What a robot holds of its neighbours' states between receiving them and deciding: one inbox per timing mode.

Both take validated ``RobotState`` messages (``protocol.Intake`` has checked them) and hand the
brain one state per neighbour; they differ in which states a decision may use (ARCHITECTURE.md,
"Information model"):

- ``LockstepInbox``: the command of tick k uses exactly the neighbours' tick k-1 states.
- ``RealtimeInbox``: the newest state per sender, as long as it is younger than ``stale_after``.

``Radio`` is the fault injection of a lossy link in front of them (``--drop-states P``), and
``RxLog`` what the robot reports of every state it took in. No I/O, no clock: the node passes
the times in.
"""

from __future__ import annotations

import random

from zflock import protocol
from zflock.nodes.runner import Drops


class Radio:
    """Independent loss of received states with probability ``p``, seeded per robot (reproducible)."""

    def __init__(self, p: float, seed: int, robot: int) -> None:
        self.p = p
        self.rng = random.Random(f"zflock-drop:{seed}:{robot}")

    def delivers(self) -> bool:
        return not (self.p and self.rng.random() < self.p)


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
    robot waiting for that sender's state knows not to wait for it any longer."""

    def __init__(self, drops: Drops) -> None:
        self.drops = drops
        self.tick = 0  # the robot's current odometry tick
        self.by_tick: dict[int, dict[int, protocol.RobotState | None]] = {}

    def add(self, msg: protocol.RobotState, delivered: bool) -> None:
        if abs(msg.tick - self.tick) > 1:  # in lockstep only ticks k-1 and k can be on the wire
            self.drops.count("state_off_tick", f"robot {msg.id} tick {msg.tick} at tick {self.tick}")
            return
        self.by_tick.setdefault(msg.tick, {})[msg.id] = msg if delivered else None

    def heard(self, tick: int, senders: set[int]) -> bool:
        """Has a state (or its loss) of ``tick`` come in from every one of ``senders``?"""
        return senders <= self.by_tick.get(tick, {}).keys()

    def missing(self, tick: int, senders: set[int]) -> list[int]:
        return sorted(senders - self.by_tick.get(tick, {}).keys())

    def take(self, k: int) -> list[protocol.RobotState]:
        """The tick k-1 states for the command of tick k (none at k = 0); older ones are stale drops."""
        held = self.by_tick.pop(k - 1, {}) if k > 0 else {}
        for t in [t for t in self.by_tick if t < k]:
            stale = self.by_tick.pop(t)
            self.drops.count("state_stale", f"{len(stale)} states of tick {t} at tick {k}", len(stale))
        return [s for s in held.values() if s is not None]


class RealtimeInbox:
    """The newest state per sender; a state older than ``stale_ns`` of simulated time is forgotten."""

    def __init__(self, drops: Drops, stale_ns: int) -> None:
        self.drops = drops
        self.stale_ns = stale_ns
        self.t_ns = 0  # the robot's current odometry time
        self.latest: dict[int, protocol.RobotState] = {}

    def add(self, msg: protocol.RobotState, delivered: bool) -> None:
        if msg.t_ns - self.t_ns > self.stale_ns:
            self.drops.count("state_future", f"robot {msg.id} at t_ns {msg.t_ns}, we are at {self.t_ns}")
            return
        old = self.latest.get(msg.id)
        if delivered and (old is None or msg.tick >= old.tick):
            self.latest[msg.id] = msg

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
