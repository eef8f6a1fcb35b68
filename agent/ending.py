"""When the run is over for a robot: only on news that can have come from the world.

Anyone who reaches the router can put ``world/status`` "done" or "aborted", so a robot believes:

- "done" only if it is plausible for this run (``Plausible.status``: the run's tick count, a tick
  at its end) and the robot has itself had the run's last odometry (lockstep; realtime: within
  the stale window of it) — else it is a counted drop and the robot goes on;
- "aborted", or the world's liveliness token going, only once the node has confirmed that no
  world token is left (``confirm``; the world undeclares its token before it says aborted). A
  stranger can put a status or undeclare a token of its own, but not remove the world's.

No I/O: the node asks Zenoh and passes the answer in. ``status`` and ``world_gone`` run on Zenoh
callback threads and only set plain attributes that the main loop reads.
"""

from __future__ import annotations

from zflock import protocol
from zflock.config import Scenario
from zflock.errors import ProtocolError
from zflock.nodes.plausibility import Plausible
from zflock.nodes.runner import Drops


class Ending:
    def __init__(self, scn: Scenario, drops: Drops) -> None:
        self.plausible = Plausible(scn)
        self.drops = drops
        window = round(scn.runtime.stale_after / self.plausible.dt) if scn.runtime.mode == "realtime" else 0
        self.last_odom = self.plausible.ticks - 1 - window  # a robot that saw "done" has had this odometry
        self.finished = ""  # why the run ended for this robot ("" while it goes on)
        self.to_confirm = ""  # an end that waits for the world's token to be confirmed gone

    def status(self, msg: protocol.WorldStatus, own_tick: int) -> bool:
        """A status off the wire; True if the main loop should wake (an end, or one to confirm)."""
        if msg.state not in ("done", "aborted"):
            return False
        try:
            self.plausible.status(msg)
            if msg.state == "done" and not (msg.tick >= msg.ticks and own_tick >= self.last_odom):
                raise ProtocolError(f"done at tick {msg.tick} while this robot is at odometry {own_tick}", "implausible")
        except ProtocolError as exc:
            self.drops.count(f"status_{exc.reason}", str(exc))
            return False
        reason = f"world {msg.state}" + (f": {msg.reason[:200]}" if msg.reason else "")
        if msg.state == "done":
            self.finished = reason
        else:
            self.to_confirm = reason
        return True

    def world_gone(self) -> None:
        self.to_confirm = self.to_confirm or "world gone"

    def confirm(self, world_present: bool) -> None:
        """The node's answer to ``to_confirm``: is a world token still there?"""
        if not self.to_confirm:
            return
        if world_present:
            self.drops.count("status_unconfirmed", f"{self.to_confirm}, yet the world's token is there")
        else:
            self.finished = self.finished or self.to_confirm
        self.to_confirm = ""
