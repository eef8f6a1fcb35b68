"""The world's realtime clock (``world.node``'s ``World`` in realtime mode): nothing waits for a robot."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from zflock import protocol
from zflock.errors import ProtocolError
from zflock.world import tick

if TYPE_CHECKING:
    from zflock.world.node import World

WARM_UP_S = 5.0  # longest hold of the clock at t = 0 for the robots to hear each other


def odometry_every(world_hz: float, control_hz: float) -> int:
    """World ticks per odometry (and beta) sent: the largest whole number that keeps the odometry
    rate at or above the robots' control rate. A robot takes the newest odometry once per control
    step, so more of them (100 Hz for 50 Hz control was two per step, 20 Hz five) only cost every
    process (the world's encodes and puts, the router, each robot's intake) and told it nothing."""
    return max(1, int(world_hz // control_hz))


def run(self: World) -> None:
    """The realtime clock: steps at world_hz x time_scale per wall second with each robot's latest command."""
    rt = self.scn.runtime
    period = self.dt / rt.time_scale  # wall seconds per step
    every = odometry_every(rt.world_hz, rt.control_hz)
    latest: dict[int, protocol.Command] = {}
    self.running = True
    self.status("running")
    if not self.start_tick:  # a resumed world's robots heard each other long ago
        _warm_up(self, period * every, latest)
    t0 = self._last_status = self._last_health = time.monotonic() - self.start_tick * period
    for k in range(self.start_tick, self.ticks):
        self._set_tick(k)
        delay = t0 + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif delay < -period:
            self.counters["late_steps"] = self.counters.get("late_steps", 0) + 1
        _, died = self._apply_liveness()
        for i in died:
            latest.pop(i, None)
        if k % every == 0:  # absolute ticks: a resumed world sends on the same ones
            self.publish_tick()
        _latest_commands(self, latest)
        self._step(latest, k - self.brake_window)  # runtime.brake_after: a late robot's last command holds till then
        self._tick_done()

def _latest_commands(self: World, latest: dict[int, protocol.Command]) -> None:
    now = time.monotonic()
    while (sample := self.cmd_sub.try_recv()) is not None:
        msg = self.take(sample)
        if msg is None or msg.id not in self.live.robots:
            continue
        try:
            self.gate.admit(msg, self.tick, now)
        except ProtocolError as exc:
            self.drops.count(f"cmd_{exc.reason}", str(exc), sender=msg.id)
            continue
        latest[msg.id] = msg
        self._commanded(msg.id)

def _warm_up(self: World, period: float, latest: dict[int, protocol.Command]) -> None:
    """Realtime: hold the clock at X_0 until every live robot commands with the neighbours it
    should have heard (its neighbours in G(0), rule 1), so that t = 0 means what it means in
    lockstep; at most WARM_UP_S."""
    want = tick.initial_neighbours(self.scn, self.state)

    def unheard() -> list[int]:
        return sorted(k for k in self.live.robots if k not in latest or not want[k] <= set(latest[k].neighbours))

    deadline = time.monotonic() + WARM_UP_S
    while time.monotonic() < deadline:
        self._apply_liveness()
        self.publish_tick()  # X_0, nothing applied yet
        time.sleep(period)  # robots step on X_0 at their own rate meanwhile
        _latest_commands(self, latest)
        if not unheard():
            return
    self.drops.count("warm_up_timeout", f"robots {unheard()} had not heard all their neighbours")
