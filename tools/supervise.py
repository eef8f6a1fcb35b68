"""``zflock run``'s watch over its run: progress from the world's status, and the nodes it owns
restarted when they die (faults are normal operation, issue 13).

- The **world** is started with ``--checkpoint`` (``<run folder>/world.ckpt``, every published
  tick); one that exits other than 0 before the run's end, once it has written a checkpoint, is
  started again with ``--resume``, and the robots, which wait ``runtime.run_timeout`` for a lost
  world, go on from that tick (a world that failed before its first tick ends the run as before).
- The **recorder** is started again with the same ``--out``: it writes the next part of the run
  (``run.part2.mcap`` ...), which the analysis reads with the first as one run.
- The **router** is started again on the same endpoint; every client reconnects to it.

Each at most ``MAX_RESTARTS`` times, then the run fails as before. Robots are not restarted
here: a robot is anyone's process (another machine may run it), and one that died is noticed,
braked by the world and welcome back whenever it is started again.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import zenoh
from tqdm import tqdm

from zflock import keys, protocol
from zflock.config import Scenario
from zflock.errors import LaunchError, ProtocolError
from zflock.nodes.runner import Stopped, StopSignals

MAX_RESTARTS = 3  # per node
RESTARTED = ("router", "recorder", "world")


def _say(text: str) -> None:
    tqdm.write(f"zflock run: {text}", file=sys.stderr)


class Supervisor:
    """Follows one run until its world has ended; restarts the nodes of ``RESTARTED`` that die."""

    def __init__(self, launch, scn: Scenario, run: str, stop: StopSignals, can_resume: Callable[[], bool]) -> None:
        self.launch = launch
        self.scn = scn
        self.run = run
        self.stop = stop
        self.can_resume = can_resume  # has the world written a checkpoint (it started the run)?
        self.restarts: dict[str, int] = {}
        self.last: protocol.WorldStatus | None = None
        self.dead_robots: set[str] = set()

    def child(self, name: str):
        return next((c for c in self.launch.children if c.name == name), None)

    def _restart(self, c, extra: list[str]) -> None:
        n = self.restarts.get(c.name, 0)
        if n >= MAX_RESTARTS:
            raise LaunchError(f"{c.name} exited with {c.proc.returncode} for the {n + 1}th time; see {c.log}:\n{self.launch.tail(c)}")
        self.restarts[c.name] = n + 1
        new = self.launch.restart(c, extra)
        at = f" at tick {self.last.tick}" if self.last is not None else ""
        _say(f"{c.name} exited with {c.proc.returncode}{at}; started again ({n + 1} of {MAX_RESTARTS}), log {new.log}")

    def _ending(self) -> bool:
        return self.last is not None and self.last.state in ("done", "aborted")

    def check(self) -> bool:
        """One look at the children (``last``: the world's latest status): restart the dead, say
        who died; True once the world has exited for good."""
        world = self.child("world")
        if not world.alive():
            if world.proc.returncode == 0 or self._ending() or not self.can_resume():
                return True  # done, or it never got to a tick: nothing to go on from
            self._restart(world, ["--resume"])
        for name in ("router", "recorder"):
            c = self.child(name)
            # A recorder ends by itself (0) once the world said done, while the world lingers.
            if c is not None and not c.alive() and not (c.proc.returncode == 0 and self._ending()):
                self._restart(c, [])
        for c in self.launch.children:
            if c.name.startswith("robot") and not self._ending() and not c.alive() and c.name not in self.dead_robots:
                self.dead_robots.add(c.name)
                _say(f"{c.name} exited with {c.proc.returncode}; see {c.log}")
        return False

    def watch(self, session: zenoh.Session, show: bool) -> protocol.WorldStatus | None:
        """Until the world has exited for good (0, or out of restarts): the world's last status."""
        sub = session.declare_subscriber(keys.status(self.run), zenoh.handlers.FifoChannel(4096))
        intake = protocol.Intake(self.run, self.scn.robots)
        bar = tqdm(total=self.scn.timing.duration, unit="sim s", disable=not show, file=sys.stderr, dynamic_ncols=True,
                   bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim s [{elapsed}<{remaining}, {rate_fmt}]{postfix}")

        def drain() -> None:
            while (s := sub.try_recv()) is not None:
                try:
                    msg = intake.take(str(s.key_expr), s.payload.to_bytes())
                except ProtocolError:
                    continue  # not the world's (the status key carries nothing else)
                self.last = msg
                bar.n = min(msg.t_ns * 1e-9, self.scn.timing.duration)
                bar.set_postfix_str(f"{msg.state}, {len(msg.alive)}/{self.scn.robots} robots alive", refresh=False)
                bar.refresh()

        try:
            while True:
                if self.stop.requested:
                    raise Stopped(self.stop.signum)
                drain()
                if not self.child("world").alive():
                    drain()  # its last words
                if self.check():
                    return self.last
                time.sleep(0.05)  # the launcher only watches: a relaxed poll costs the robots nothing
        finally:
            bar.close()
