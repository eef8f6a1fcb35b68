"""A robot's inputs: its subscriptions, and every received sample through the ``Intake`` into its inbox.

In: its ``odom`` (true state from the world), its ``beta`` (obstacle agents, sent just before the
odometry) and the ``state`` keys of the grid cells around it. Range limiting: it subscribes to
``state/<cx>/<cy>/*`` for the cells of ``keys.cells_in_range(x, y, R + subscribe_margin,
cell_size)`` only, and re-subscribes (new cells first, the old ones drained, then undeclared) once
the robot moved more than margin/2, so the router drops far robots' states.

Untrusted input: every sample goes through the ``Intake``, then states and odometry through the
inbox's ``Screen`` (plausibility, consistency, two senders); each refusal is a counted drop.

Radio faults (the scenario's ``[faults]``, or ``--drop-states P`` as independent loss): between the
``Intake`` and the inbox each state goes through this robot's ``faults.Radio``, one seeded link per
sender: lost (``injected_drop``), delayed (``injected_delay``), held back behind the link's next
state (``injected_reorder``), delivered twice (``injected_duplicate``), or cut by a radio partition
(``injected_partition``). The t = 0 states pass untouched: they are the start handshake, which a
field system repeats until every robot has its G(0) (the paper's start). The radio's clock is the
state's own tick in lockstep (a state of tick t is due for command t + 1 + its delay: the same
for every run of the seed, however the processes are scheduled) and the wall clock in realtime
(due its delay after its ``sent_ns``, never before it arrived);
``drain_states`` hands over what is due. The ``RxLog`` lists what was delivered, in delivery
order, with its age at delivery. Without faults states go straight in, as before.
The node (``agent.node``) runs the loops and publishes.
"""

from __future__ import annotations

import math
import time

import msgspec
import zenoh

from zflock import faults, keys, protocol
from zflock.agent.inbox import LockstepInbox, RealtimeInbox, RxLog, Screen
from zflock.config import Faults, Scenario
from zflock.errors import ProtocolError
from zflock.faults import Fate, Radio, levels
from zflock.nodes.plausibility import claimed_robot
from zflock.nodes.runner import Drops

CHANNEL = 8192  # FifoChannel capacity: room for many ticks of states from one cell


class Receiver:
    """Robot ``rid``'s subscriptions and what it holds of what arrived on them."""

    def __init__(self, session: zenoh.Session, scn: Scenario, rid: int, run: str, drops: Drops, drop_states: float = 0.0) -> None:
        self.s = session
        self.scn = scn
        self.id = rid
        self.run = run
        self.drops = drops
        rt = scn.runtime
        self.margin = rt.subscribe_margin
        self.radius = scn.params.R + rt.subscribe_margin
        self.cell_size = rt.cell_size
        self.intake = protocol.Intake(run, scn.robots, len(scn.obstacles))
        self.screen = Screen(scn, drops)  # physical plausibility of states and odometry
        self.lockstep = rt.mode != "realtime"
        self.radio = radio_of(scn, rid, drop_states)  # None: a perfect radio
        self.rx = RxLog()
        self.inbox: LockstepInbox | RealtimeInbox = (
            RealtimeInbox(drops, self.screen, round(rt.stale_after * 1e9)) if rt.mode == "realtime" else LockstepInbox(drops, self.screen)
        )
        self.odom_sub = session.declare_subscriber(keys.odom(run, rid), zenoh.handlers.FifoChannel(CHANNEL))
        self.beta_sub = session.declare_subscriber(keys.beta(run, rid), zenoh.handlers.FifoChannel(CHANNEL))
        self.cells: dict[keys.Cell, zenoh.Subscriber] = {}
        self.cell_subs: list[zenoh.Subscriber] = []
        self.sub_at: tuple[float, float] | None = None
        self.betas: dict[int, list[protocol.ProjectionAgent]] = {}
        self.resubscriptions = 0

    # -- subscriptions
    def resubscribe(self, x: float, y: float) -> None:
        want = keys.cells_in_range(x, y, self.radius, self.cell_size)
        for c in want - self.cells.keys():  # new ones first: no gap in coverage
            # A ring drops the oldest when full: a flood on a cell costs states, never a stalled Zenoh thread.
            self.cells[c] = self.s.declare_subscriber(keys.state_cell(self.run, c), zenoh.handlers.RingChannel(CHANNEL))
        for c in self.cells.keys() - want:
            sub = self.cells.pop(c)
            self._drain(sub, time.time_ns())  # what it already holds is still valid
            sub.undeclare()
        self.cell_subs = list(self.cells.values())
        self.sub_at = (x, y)
        self.resubscriptions += 1

    def moved_from_subscription(self, x: float, y: float) -> bool:
        """Has the robot moved margin/2 from where it last subscribed?"""
        sx, sy = self.sub_at
        return math.hypot(x - sx, y - sy) > self.margin / 2

    # -- receive: every sample through the Intake, then into the inbox
    def take_odom(self, sample: zenoh.Sample) -> protocol.Odometry | None:
        payload = sample.payload.to_bytes()
        if not payload:
            return None  # our own wake-up
        try:
            msg = self.intake.take(str(sample.key_expr), payload)
        except ProtocolError as exc:
            self.drops.count(f"odom_{exc.reason}", str(exc))
            return None
        return msg if self.screen.odom(msg) else None

    def drain_betas(self, tick: int) -> None:
        while (sample := self.beta_sub.try_recv()) is not None:
            try:
                msg = self.intake.take(str(sample.key_expr), sample.payload.to_bytes())
            except ProtocolError as exc:
                self.drops.count(f"beta_{exc.reason}", str(exc))
                continue
            self.betas[msg.tick] = msg.agents
        for t in [t for t in self.betas if t < tick]:
            del self.betas[t]

    def agents_for(self, odom: protocol.Odometry) -> list[protocol.ProjectionAgent]:
        agents = self.betas.get(odom.tick, [])
        if len(agents) != odom.beta_count:
            self.drops.count("beta_missing", f"tick {odom.tick}: {len(agents)} agents, odometry says {odom.beta_count}")
            return []
        return agents

    def _drain(self, sub: zenoh.Subscriber, now_ns: int) -> None:
        take, inbox, me = self.intake.take, self.inbox, self.id
        while (sample := sub.try_recv()) is not None:
            key = str(sample.key_expr)
            try:
                msg = take(key, sample.payload.to_bytes())
            except ProtocolError as exc:
                self.drops.count(f"state_{exc.reason}", str(exc), sender=claimed_robot(key, self.scn.robots))
                continue
            if msg.id == me:  # our own id on another's key: never ours (we do not hear ourselves)
                self.drops.count("state_own_id", key, sender=me)
                continue
            if self.radio is not None and msg.tick > 0:  # the t = 0 exchange is the start handshake: not faulted
                self._on_air(msg, now_ns)
            elif inbox.add(msg, True):  # off its tick, implausible, a jump, a second sender: counted there
                self.rx.add(msg, now_ns)

    def _on_air(self, msg: protocol.RobotState, now_ns: int) -> None:
        if self.lockstep:
            if not self.inbox.on_air(msg):  # off its tick: counted there
                return
            fate = self.radio.offer(msg.id, msg, msg.tick, msg.tick, t_ns=msg.t_ns)
        else:
            # Delay counts from the sending, as a radio's latency does (sent_ns is the sender's wall clock).
            fate = self.radio.offer(msg.id, msg, now_ns, msg.tick, since=msg.sent_ns, t_ns=msg.t_ns)
        self._count(fate)

    def _count(self, fate: Fate) -> None:
        # A lost state stays out of the rx log, as on a lossy radio; the others show there as delivered.
        if fate.lost:
            self.drops.count("injected_partition" if fate.cut else "injected_drop")
            return
        if fate.delay:
            self.drops.count("injected_delay")
        if fate.held:
            self.drops.count("injected_reorder")
        if fate.copies > 1:
            self.drops.count("injected_duplicate")

    def _release(self, now_ns: int) -> None:
        """Into the inbox, whatever the radio has due: in lockstep at tick k what was due by k - 1."""
        if self.lockstep:
            due = [(m, now_ns) for m, _t in self.radio.due(self.inbox.tick - 1)]
        else:
            due = self.radio.due(now_ns)
        for msg, at_ns in due:
            if self.inbox.deliver(msg):  # implausible, a jump, a second sender: counted there
                self.rx.add(msg, at_ns)

    def drain_states(self) -> None:
        now = time.time_ns()
        for sub in self.cell_subs:
            self._drain(sub, now)
        if self.radio is not None:
            self._release(now)


def radio_of(scn: Scenario, rid: int, drop_states: float = 0.0) -> Radio | None:
    """Robot ``rid``'s radio, None if it is perfect; ``--drop-states P`` sets the independent loss."""
    f = scn.faults or Faults()
    if drop_states:
        f = msgspec.structs.replace(f, loss=drop_states)
    lv = levels(f, scn.runtime.mode)
    if f.receivers and rid not in f.receivers:
        lv = faults.Levels()  # no fault into this robot, but the partitions still cut it
    if not lv.active and not f.partitions:
        return None
    return Radio(lv, scn.seed, rid, (lambda j: faults.applies(f, rid, j)) if f.senders else None, faults.cuts_of(f))
