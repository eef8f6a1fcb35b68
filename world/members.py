"""Who the world counts as a robot: liveliness tokens, and which of them have commanded.

A liveliness token alone is not a robot: anyone who reaches the router can declare
``alive/robot/7`` (a ghost for a robot that is not running, or a second token for a real one
that then dies). So the world's lockstep barrier waits for ``Members.waiting``: at tick 0 every
token (they must all command tick 0), later only tokens that have commanded since they appeared;
and a robot whose command has not come within ``runtime.robot_timeout`` is declared dead (braked,
its id out of the status's ``alive``) until it commands again. ``Braking`` follows who
is braked for the log and the health counters. No Zenoh here: the world node feeds it events and
the time.
"""

from __future__ import annotations

import logging
import queue
from dataclasses import dataclass, field

import zenoh

from zflock import protocol
from zflock.nodes.runner import Drops


@dataclass
class Liveness:
    """Liveliness tokens, fed by the liveliness callback through a queue (the main loop applies it)."""

    n: int
    robots: set[int] = field(default_factory=set)
    nodes: set[str] = field(default_factory=set)
    events: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)
    ended: bool = False  # after the world's done a robot that goes has left, not died

    def apply(self, log: logging.Logger) -> tuple[set[int], set[int]]:
        """Apply queued events; returns (robots that appeared, robots that died)."""
        born: set[int] = set()
        died: set[int] = set()
        while True:
            try:
                kind, key = self.events.get_nowait()
            except queue.Empty:
                return born, died
            parts = key.split("/")
            if len(parts) == 5 and parts[3] == "robot":
                rid = int(parts[4]) if parts[4].isdigit() and len(parts[4]) < 9 else -1
                if not 0 <= rid < self.n:
                    continue
                if kind == zenoh.SampleKind.PUT and rid not in self.robots:
                    self.robots.add(rid)
                    born.add(rid)
                    died.discard(rid)
                    log.info("robot %d alive", rid)
                elif kind == zenoh.SampleKind.DELETE and rid in self.robots:
                    self.robots.discard(rid)
                    died.add(rid)
                    born.discard(rid)
                    if self.ended:
                        log.info("robot %d left", rid)
                    else:
                        log.warning("robot %d died (liveliness token gone)", rid)
            elif len(parts) == 4:
                (self.nodes.add if kind == zenoh.SampleKind.PUT else self.nodes.discard)(parts[3])


@dataclass
class Members:
    """The robots among the tokens: who has commanded, who timed out."""

    members: set[int] = field(default_factory=set)  # commanded since its token appeared
    timed_out: set[int] = field(default_factory=set)  # declared dead for silence; back when it commands

    def waiting(self, k: int, tokens: set[int], first: int = 0) -> set[int]:
        """Whose command of tick ``k`` the barrier waits for: every token at the ``first`` tick (0, or a resumed world's)."""
        return set(tokens) if k == first else tokens & self.members

    def alive(self, tokens: set[int], running: bool) -> list[int]:
        """The status's ``alive``: before the start every token; then tokens that are robots."""
        return sorted(tokens & self.members if running else tokens)

    def commanded(self, rid: int) -> bool:
        """Robot ``rid`` sent a valid command; True if that made it a member (again)."""
        self.timed_out.discard(rid)
        if rid in self.members:
            return False
        self.members.add(rid)
        return True

    def gone(self, rid: int) -> None:
        """Its token went: it must command again to count (a ghost token never does)."""
        self.members.discard(rid)

    def time_out(self, rids: set[int]) -> None:
        self.members -= rids
        self.timed_out |= rids


BRAKE_LOG_S = 1.0  # log who starts or stops being braked at most this often (a racing hijacker toggles it every tick)


@dataclass
class Braking:
    """The robots the world brakes (no fresh command, ``tick.world_commands``), as it changes."""

    now: list[int] = field(default_factory=list)  # ascending, as of the last tick
    logged: list[int] = field(default_factory=list)  # as last logged
    log_at: float = -BRAKE_LOG_S

    def update(self, braked: list[int], k: int, counters: dict[str, int], log: logging.Logger, t: float) -> None:
        """Count tick ``k``'s braked robots (``braked_ticks``: robot-ticks; ``brakings``: stretches
        begun) and log who starts or stops at most every BRAKE_LOG_S (``t``: monotonic s)."""
        counters["braked_ticks"] = counters.get("braked_ticks", 0) + len(braked)
        if braked != self.now:
            counters["brakings"] = counters.get("brakings", 0) + len(set(braked) - set(self.now))
            self.now = braked
        if braked == self.logged or t - self.log_at < BRAKE_LOG_S:
            return  # a change within BRAKE_LOG_S of the last line is logged once that has passed
        on, off = sorted(set(braked) - set(self.logged)), sorted(set(self.logged) - set(braked))
        if on:
            log.warning("tick %d: robots %s have no fresh command: braked", k, on)
        if off:
            log.info("tick %d: robots %s command again: no longer braked", k, off)
        self.logged, self.log_at = braked, t


def barrier_take(
    msg: protocol.Command, k: int, tokens: set[int], cmds: dict[int, protocol.Command],
    conflicts: set[int], last_cmds: dict[int, protocol.Command], drops: Drops,
) -> bool:
    """Lockstep: file one valid command into tick ``k``'s ``cmds``; True if it shows a robot commanding.

    A second, different command for a robot at one tick (or one differing from what was applied
    at the last tick) is a second sender: it goes into ``conflicts`` and is counted, never applied.
    """
    i = msg.id
    if i not in tokens:
        drops.count("cmd_not_alive", f"robot {i}", sender=i)
        return False
    if msg.tick != k:
        held = last_cmds.get(i)
        two = msg.tick == k - 1 and held is not None and _differ(held, msg)
        drops.count("cmd_two_senders" if two else "cmd_stale", f"robot {i} tick {msg.tick} at tick {k}", sender=i)
        return True  # late, yet alive and commanding: waited for from the next tick on
    if i in cmds:
        if _differ(cmds[i], msg):
            conflicts.add(i)
            drops.count("cmd_two_senders", f"robot {i} tick {k}: two different commands", sender=i)
        else:
            drops.count("cmd_duplicate", f"robot {i} tick {k}", sender=i)
        return False
    cmds[i] = msg
    return True


def _differ(a: protocol.Command, b: protocol.Command) -> bool:
    return (a.u, a.tau, a.neighbours, a.seq) != (b.u, b.tau, b.neighbours, b.seq)
