"""When the run is over for a robot: only on news that can have come from the world.

Anyone who reaches the router can put ``world/status`` "done" or "aborted", so a robot believes:

- "done" only if it is plausible for this run (``Plausible.status``: the run's tick count, a tick
  at its end) and the robot has itself had the run's last odometry (lockstep; realtime: within
  the stale window of it) — else it is a counted drop and the robot goes on;
- "aborted" only once the node has confirmed that no world token is left (``confirm``; the world
  undeclares its token before it says aborted). A stranger can put a status or undeclare a token
  of its own, but not remove the world's.

A lost world is waited out, not believed at once: the world's token gone (confirmed as above),
or no odometry for a while (``silent``: a cut link, a frozen world), makes the robot *wait*
(``waiting``) — braking in realtime — for up to ``runtime.run_timeout`` wall seconds. An
odometry the robot accepts (``back``) ends the wait; only a wait that outlasts run_timeout ends
the run ("world gone"). A stranger can therefore neither end a robot (it cannot remove the
world's token) nor stall it for longer than run_timeout.

No I/O, no clock: the node asks Zenoh and passes the answer and its monotonic time in.
``status`` and ``world_gone`` run on Zenoh callback threads and only set plain attributes that
the main loop reads.
"""

from __future__ import annotations

from zflock import protocol
from zflock.config import Scenario
from zflock.errors import ProtocolError
from zflock.nodes.plausibility import Plausible
from zflock.nodes.runner import Drops

GONE = "world gone"


class Ending:
    def __init__(self, scn: Scenario, drops: Drops) -> None:
        self.plausible = Plausible(scn)
        self.drops = drops
        window = round(scn.runtime.stale_after / self.plausible.dt) if scn.runtime.mode == "realtime" else 0
        self.last_odom = self.plausible.ticks - 1 - window  # a robot that saw "done" has had this odometry
        self.run_timeout = scn.runtime.run_timeout
        self.finished = ""  # why the run ended for this robot ("" while it goes on)
        self.to_confirm = ""  # an end that waits for the world's token to be confirmed gone
        self.lost_at: float | None = None  # when the world was found lost (monotonic s); None while it is there
        self.waits = 0  # how many times the world was lost and waited for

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
        self.to_confirm = self.to_confirm or GONE

    def confirm(self, world_present: bool, now: float) -> None:
        """The node's answer to ``to_confirm``: is a world token still there?"""
        if not self.to_confirm:
            return
        if world_present:
            self.drops.count("status_unconfirmed", f"{self.to_confirm}, yet the world's token is there")
        elif self.to_confirm == GONE:
            self.lose(now)  # waited out, not believed at once: a partition heals, a world returns
        else:
            self.finished = self.finished or self.to_confirm
        self.to_confirm = ""

    def lose(self, now: float) -> None:
        """The world is lost (token confirmed gone, or silent): start waiting, if not already."""
        if self.lost_at is None:
            self.lost_at = now
            self.waits += 1

    @property
    def waiting(self) -> bool:
        return self.lost_at is not None

    def back(self) -> None:
        """An odometry was accepted: the world is there again."""
        self.lost_at = None

    def expire(self, now: float) -> None:
        """Ends the run once the world has been lost for run_timeout."""
        if self.lost_at is not None and now - self.lost_at >= self.run_timeout:
            self.finished = self.finished or GONE


RESEND_EVERY_S = 0.2  # at most one repeat of a command this often: a replayed odometry cannot make us flood


class LastCommand:
    """The robot's last lockstep command, sent again when its world comes back at that tick.

    A world restarted from its checkpoint (``world.checkpoint``) publishes the tick it last
    published again; a robot that had already commanded it is waiting for the next one. It
    repeats the very same command bytes if the odometry is the one it decided on (same tick and
    kinematics), so the run goes on as if the world had never gone; any other odometry of a
    tick gone by stays a stale drop. No I/O: the node puts what ``again`` returns.
    """

    def __init__(self) -> None:
        self.key: tuple | None = None
        self.payload = b""
        self.sent_at = -float("inf")

    @staticmethod
    def _key(odom: protocol.Odometry) -> tuple:
        return (odom.tick, odom.t_ns, odom.x, odom.y, odom.theta, odom.v, odom.w)

    def keep(self, odom: protocol.Odometry, payload: bytes) -> None:
        self.key, self.payload = self._key(odom), payload

    def again(self, odom: protocol.Odometry, now: float) -> bytes | None:
        if self.key is None or self._key(odom) != self.key or now - self.sent_at < RESEND_EVERY_S:
            return None
        self.sent_at = now
        return self.payload
