"""Physical plausibility of what arrives over Zenoh: pure checks of messages against the scenario.

``protocol.Intake`` makes sure a message is well formed; this makes sure it could be true. Anyone
who reaches the router can put a well-formed lie (a neighbour 1 m away, theta = 1e300, a command
of tick 2**62), so every node also checks, with the scenario's ``[arena]``:

- ``Plausible.kinematics``: a state or odometry inside the arena, |v| <= v_max, |w| <= w_max,
  |theta| within what w_max allows since the start, its time stamp the one its tick has, its tick
  within the run;
- ``Plausible.command``: |u|, |tau| <= cmd_max, a tick within the run, neighbours that are robots;
- ``Plausible.status``: the run's tick count, a tick within it;
- ``Plausible.check``: whichever of these a message's type has (the recorder's one call);
- ``Tracks``: a sender's state consistent with its previous one (no jump farther than v_max * dt
  allows); a second self-consistent stream for one id is two senders, reported as such;
- ``CommandGate`` (realtime): a command only within a window of the world's current tick, in
  order, with no implausible jump of its sequence number.

Every refusal is a ``ProtocolError`` with a ``reason`` (``implausible``, ``jump``, ``two_senders``,
``off_window``, ``out_of_order``, ``seq_jump``, ``duplicate``) that the node counts per reason
and per sender. No I/O, no clock: times are the messages' own simulated ``t_ns``.
"""

from __future__ import annotations

import math

from zflock import keys, protocol
from zflock.config import ExplicitLayout, Scenario
from zflock.errors import ProtocolError

TIME_SLACK_NS = 1_000_000  # t_ns may differ from round(tick * dt * 1e9) by rounding only; 1 ms is plenty
JUMP_SLACK = 1e-6  # [m, rad]: floating-point slack of the reach v_max * dt
RESYNC_S = 0.5  # a believed track silent this long (simulated s) gives way to the stream that goes on
SEQ_SLACK = 64  # realtime: a robot's seq may run this far ahead of what its control rate explains


def claimed_robot(key: str, robots: int) -> int | None:
    """The robot id a sample's key names, if it is one of the run's (to count a refusal per sender)."""
    try:
        rid = keys.parse(key).robot
    except ValueError:
        return None
    return rid if rid is not None and rid < robots else None


def world_dt(scn: Scenario) -> float:
    """The world's step in the scenario's mode (realtime integrates at world_hz)."""
    return 1.0 / scn.runtime.world_hz if scn.runtime.mode == "realtime" else scn.timing.dt


class Plausible:
    """The stateless checks of one run's messages (built once per node from its scenario)."""

    def __init__(self, scn: Scenario) -> None:
        self.arena = scn.arena
        self.robots = scn.robots
        self.dt = world_dt(scn)
        self.ticks = round(scn.timing.duration / self.dt)
        if isinstance(scn.init, ExplicitLayout):
            theta0 = max((abs(r.theta) for r in scn.init.robot), default=0.0)
        else:
            theta0 = max(abs(t) for t in scn.init.theta_range)
        self.theta0 = theta0 + 2 * math.pi

    def _tick(self, msg: protocol.Message, last: int) -> None:
        if msg.tick > last:
            raise ProtocolError(f"{type(msg).__name__} of robot {getattr(msg, 'id', '?')}: tick {msg.tick} beyond the run's {last}", "implausible")
        if abs(msg.t_ns - round(msg.tick * self.dt * 1e9)) > TIME_SLACK_NS:
            raise ProtocolError(f"{type(msg).__name__}: t_ns {msg.t_ns} is not the time of tick {msg.tick}", "implausible")

    def kinematics(self, msg: protocol.RobotState | protocol.Odometry) -> None:
        """A state (or odometry) a robot could physically be in at its tick; ProtocolError ``implausible``."""
        self._tick(msg, self.ticks)
        ar = self.arena
        theta_max = self.theta0 + ar.w_max * (msg.t_ns * 1e-9 + 1.0)
        if not (abs(msg.x) <= ar.half_size and abs(msg.y) <= ar.half_size):
            raise ProtocolError(f"robot {msg.id} at ({msg.x:.6g}, {msg.y:.6g}) is outside the arena (half size {ar.half_size:g} m)", "implausible")
        if not (abs(msg.v) <= ar.v_max and abs(msg.w) <= ar.w_max and abs(msg.theta) <= theta_max):
            raise ProtocolError(f"robot {msg.id}: v {msg.v:.6g}, w {msg.w:.6g}, theta {msg.theta:.6g} beyond the arena's limits", "implausible")

    def command(self, msg: protocol.Command) -> None:
        """A command a robot of this run could have computed; ProtocolError ``implausible``."""
        self._tick(msg, self.ticks - 1)
        cap = self.arena.cmd_max
        if not (abs(msg.u) <= cap and abs(msg.tau) <= cap):
            raise ProtocolError(f"command of robot {msg.id}: u {msg.u:.6g}, tau {msg.tau:.6g} beyond cmd_max {cap:g}", "implausible")
        if any(j >= self.robots or j == msg.id for j in msg.neighbours):
            raise ProtocolError(f"command of robot {msg.id}: neighbours {msg.neighbours[:8]} are not other robots", "implausible")

    def status(self, msg: protocol.WorldStatus) -> None:
        """A world status of this run: its total ticks are the run's, its tick within them."""
        if msg.ticks != self.ticks:
            raise ProtocolError(f"status says the run has {msg.ticks} ticks; it has {self.ticks}", "implausible")
        self._tick(msg, self.ticks)

    def check(self, msg: protocol.Message) -> None:
        """The check of ``msg``'s type, if it has one (states, odometry, commands, status)."""
        t = type(msg)
        if t is protocol.RobotState or t is protocol.Odometry:
            self.kinematics(msg)
        elif t is protocol.Command:
            self.command(msg)
        elif t is protocol.WorldStatus:
            self.status(msg)


def consistent(prev: protocol.RobotState | protocol.Odometry, new: protocol.RobotState | protocol.Odometry, v_max: float, w_max: float) -> bool:
    """Could one body have gone from ``prev`` to ``new`` in the simulated time between them?"""
    dt = abs(new.t_ns - prev.t_ns) * 1e-9
    reach = v_max * dt + JUMP_SLACK
    return math.hypot(new.x - prev.x, new.y - prev.y) <= reach and abs(new.theta - prev.theta) <= w_max * dt + JUMP_SLACK


class Tracks:
    """Per robot id the state believed last; a state that contradicts it is refused.

    ``check(msg)`` returns normally for a state consistent with the believed track (which then
    moves on) and raises ``jump`` for one that is not. A refused stream that is itself consistent
    from one message to the next is a second sender for the id: ``two_senders``. If the believed
    track goes silent for RESYNC_S while the other goes on, the other is believed (the first one
    seen may have been the lie).
    """

    def __init__(self, v_max: float, w_max: float, resync_s: float = RESYNC_S) -> None:
        self.v_max, self.w_max = v_max, w_max
        self.resync_ns = round(resync_s * 1e9)
        self.believed: dict[int, protocol.RobotState | protocol.Odometry] = {}
        self.rival: dict[int, protocol.RobotState | protocol.Odometry] = {}

    def check(self, msg: protocol.RobotState | protocol.Odometry) -> None:
        i = msg.id
        prev = self.believed.get(i)
        if prev is None or consistent(prev, msg, self.v_max, self.w_max):
            if prev is None or msg.t_ns >= prev.t_ns:
                self.believed[i] = msg
            return
        rival = self.rival.get(i)
        self.rival[i] = msg
        if msg.t_ns - prev.t_ns > self.resync_ns:  # what we believed went silent: follow the stream that goes on
            self.believed[i] = msg
            del self.rival[i]
            return
        if rival is not None and consistent(rival, msg, self.v_max, self.w_max):
            raise ProtocolError(f"robot {i}: two senders (a second consistent stream at ({msg.x:.3f}, {msg.y:.3f}))", "two_senders")
        raise ProtocolError(f"robot {i}: jump from ({prev.x:.3f}, {prev.y:.3f}) at t_ns {prev.t_ns} to ({msg.x:.3f}, {msg.y:.3f}) at t_ns {msg.t_ns}", "jump")

    def forget(self, i: int) -> None:
        self.believed.pop(i, None)
        self.rival.pop(i, None)


class CommandGate:
    """Realtime: which of a robot's commands may replace the one the world applies.

    A command counts only if its tick is within ``window`` ticks of the world's current tick ``k``
    (never ahead of it), it is newer than the one held (by (tick, seq)), and its seq has not run
    ahead of what the robot's control rate (``seq_per_s`` per wall second) explains since the held
    one. The same (tick, seq) with other values is a second sender for the id. ``now_s`` is the
    caller's monotonic clock (passed in: no clock here).
    """

    def __init__(self, window: int, seq_per_s: float) -> None:
        self.window = window
        self.seq_per_s = seq_per_s
        self.held: dict[int, tuple[protocol.Command, float]] = {}  # id -> (command, when taken)

    def admit(self, msg: protocol.Command, k: int, now_s: float) -> None:
        if not k - self.window <= msg.tick <= k:
            raise ProtocolError(f"command of robot {msg.id} for tick {msg.tick} at world tick {k} (window {self.window})", "off_window")
        old = self.held.get(msg.id)
        if old is not None:
            prev, t_prev = old
            if (msg.tick, msg.seq) == (prev.tick, prev.seq):
                same = (msg.u, msg.tau, msg.neighbours) == (prev.u, prev.tau, prev.neighbours)
                raise ProtocolError(f"robot {msg.id}: tick {msg.tick} seq {msg.seq} again", "duplicate" if same else "two_senders")
            if (msg.tick, msg.seq) < (prev.tick, prev.seq):
                raise ProtocolError(f"robot {msg.id}: (tick, seq) ({msg.tick}, {msg.seq}) after ({prev.tick}, {prev.seq})", "out_of_order")
            if msg.seq > prev.seq + SEQ_SLACK + 2 * self.seq_per_s * max(0.0, now_s - t_prev):
                raise ProtocolError(f"robot {msg.id}: seq {msg.seq} after {prev.seq}, {now_s - t_prev:.3f} s ago", "seq_jump")
        self.held[msg.id] = (msg, now_s)

    def forget(self, i: int) -> None:
        self.held.pop(i, None)
