"""``zflock agent --id I --run RUN [-e ENDPOINT] [SCENARIO]``: one robot — its ``Brain`` between its Zenoh inputs and outputs.

Both timing modes loop: receive (``Intake``) -> inbox (``agent.inbox``) -> brain (``Brain.decide``,
the pure laws) -> publish. In: its ``odom`` (true state from the world), its ``beta`` (obstacle
agents, sent just before the odometry), the ``state`` keys of the grid cells around it, the
world's ``status``. Out: its ``state`` (on its cell's key), ``cmd``, ``rx`` (the states it took in
per tick), ``health``; liveliness token ``alive/robot/<id>``. Without a SCENARIO file it asks the
world for the scenario and its start (``zflock.nodes.spec``): it needs nothing but the endpoint.

Range limiting: it subscribes to ``state/<cx>/<cy>/*`` for the cells of ``keys.cells_in_range(x,
y, R + subscribe_margin, cell_size)`` only, and re-subscribes (new cells first, the old ones
drained, then undeclared) once it moved more than margin/2, so the router drops far robots' states.

Timing (ARCHITECTURE.md, "Information model"): in lockstep, on odometry tick k the robot
publishes its state k, then decides from exactly the tick k-1 states, waiting (bounded) for a
state from every robot that was within R + margin/4 of it a tick before, in case Zenoh has not
delivered it yet. In realtime it runs its own control loop at control_hz (x time_scale per wall
second) with the latest odometry and neighbour states younger than stale_after; a step finishing
after the next release is a deadline miss.

Untrusted input: every sample goes through the ``Intake``, then states and odometry through the
inbox's ``Screen`` (plausibility, consistency, two senders) and news of the end through
``agent.ending``; each refusal is a counted drop. Fault injection (``--drop-states P``): each
received state is dropped with probability P (seeded), as a lossy radio would (``injected_drop``).
"""

from __future__ import annotations

import argparse
import math
import time

import zenoh

from zflock import keys, protocol
from zflock.agent.brain import Brain
from zflock.agent.ending import Ending
from zflock.agent.inbox import LockstepInbox, Radio, RealtimeInbox, RxLog, Screen
from zflock.config import Scenario, load_scenario
from zflock.errors import ProtocolError, ScenarioError
from zflock.layouts import initial_state
from zflock.nodes import runner, spec
from zflock.nodes.plausibility import claimed_robot
from zflock.nodes.runner import Node, Waker, probability, run_id, tick_congestion
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session

STATE_WAIT_S = 1.0  # lockstep: longest wait for an expected neighbour state (a dead one never comes)
ODOM_AHEAD = 2  # lockstep: an odometry more ticks ahead of ours than this is no world's
ASK_WORLD_S = 1.0  # confirming an end: the wait for the world's liveliness token
HEALTH_EVERY_S = 1.0
CHANNEL = 8192  # FifoChannel capacity: room for many ticks of states from one cell


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="built-in name or TOML path (default: ask the run's world for it)")
    p.add_argument("--id", type=int, required=True, help="robot id, 0 .. N-1")
    p.add_argument("--run", required=True, type=run_id, help="run id")
    p.add_argument(
        "--drop-states", type=probability, default=0.0, metavar="P",
        help="fault injection: drop each received state message with probability P (seeded; default 0)",
    )
    spec.add_start_timeout(p)
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


class Robot:
    """One robot's node: its subscriptions and publishers around a ``Brain`` and an inbox."""

    def __init__(
        self, session: zenoh.Session, scn: Scenario, rid: int, run: str, node: Node, start: protocol.Start, drop_states: float = 0.0
    ) -> None:
        self.s = session
        self.scn = scn
        self.id = rid
        self.run = run
        self.drops = node.drops
        self.log = node.log
        self.brain = Brain(rid, scn)
        self.intake = protocol.Intake(run, scn.robots, len(scn.obstacles))
        self.screen = Screen(scn, self.drops)  # physical plausibility of states and odometry
        self.ending = Ending(scn, self.drops)  # which news of the run's end to believe
        rt = scn.runtime
        self.R = scn.params.R
        self.margin = rt.subscribe_margin
        self.radius = self.R + rt.subscribe_margin
        self.cell_size = rt.cell_size
        self.realtime = rt.mode == "realtime"
        self.radio = Radio(drop_states, scn.seed, rid)
        self.rx = RxLog()
        self.inbox: LockstepInbox | RealtimeInbox = (
            RealtimeInbox(self.drops, self.screen, round(rt.stale_after * 1e9)) if self.realtime else LockstepInbox(self.drops, self.screen)
        )
        self.congestion = tick_congestion(rt.mode)
        remote = zenoh.Locality.REMOTE
        self.cmd_pub = session.declare_publisher(keys.cmd(run, rid), congestion_control=self.congestion, allowed_destination=remote)
        self.rx_pub = session.declare_publisher(keys.rx(run, rid), congestion_control=self.congestion, allowed_destination=remote)
        self.health_pub = session.declare_publisher(keys.health(run, f"robot{rid}"), allowed_destination=remote)
        self.state_pub: zenoh.Publisher | None = None
        self.state_cell: keys.Cell | None = None
        self.odom_sub = session.declare_subscriber(keys.odom(run, rid), zenoh.handlers.FifoChannel(CHANNEL))
        self.waker = Waker(session, keys.odom(run, rid))
        self.beta_sub = session.declare_subscriber(keys.beta(run, rid), zenoh.handlers.FifoChannel(CHANNEL))
        self.cells: dict[keys.Cell, zenoh.Subscriber] = {}
        self.cell_subs: list[zenoh.Subscriber] = []
        self.sub_at: tuple[float, float] | None = None
        self.status_intake = protocol.Intake(run)  # the status callback's own: it runs on a Zenoh thread
        self.status_sub = session.declare_subscriber(keys.status(run), self.drops.guard(self._on_status, "status"))
        self.world_alive = session.liveliness().declare_subscriber(
            keys.alive_node(run, "world"), self.drops.guard(self._on_world_alive, "world_alive")
        )
        self.counters: dict[str, int] = {"ticks": 0, "states_rx": 0, "resubscriptions": 0}
        self.expected: set[int] = set()  # lockstep: whose tick k-1 state the next command waits for
        self.betas: dict[int, list[protocol.ProjectionAgent]] = {}
        self.tick = 0
        self.t_ns = 0
        self.resubscribe(start.x, start.y)  # where we are, before telling the world we are alive
        self.token = session.liveliness().declare_token(keys.alive_robot(run, rid))

    # -- world events (callback threads): set a flag, wake the main loop with an empty local odometry
    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            msg = self.status_intake.take(str(sample.key_expr), sample.payload.to_bytes())
        except ProtocolError as exc:
            self.drops.count(f"status_{exc.reason}", str(exc))
            return
        if self.ending.status(msg, self.tick):
            self.waker.wake()

    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.ending.world_gone()
            self.waker.wake()

    @property
    def finished(self) -> str:
        """Why the run ended for this robot ("" while it goes on); an end that needs confirming is confirmed here."""
        if self.ending.to_confirm:  # main thread only: asks Zenoh whether the world's token is still there
            replies = self.s.liveliness().get(keys.alive_node(self.run, "world"), timeout=ASK_WORLD_S)
            self.ending.confirm(any(r.ok is not None for r in replies))
        return self.ending.finished

    def close(self) -> None:
        """Before the session closes: no callback may touch it any more."""
        self.waker.close()
        self.status_sub.undeclare()
        self.world_alive.undeclare()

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
        self.counters["resubscriptions"] += 1

    def follow(self, odom: protocol.Odometry) -> None:
        """Publish our state on our cell's key; re-subscribe once we moved margin/2."""
        cell = keys.cell_of(odom.x, odom.y, self.cell_size)
        if cell != self.state_cell:
            if self.state_pub is not None:
                self.state_pub.undeclare()
            self.state_pub = self.s.declare_publisher(
                keys.state(self.run, cell, self.id),
                congestion_control=self.congestion,
                allowed_destination=zenoh.Locality.REMOTE,  # we subscribe to our own cell
            )
            self.state_cell = cell
        self.state_pub.put(
            protocol.encode(
                protocol.RobotState(
                    run=self.run, tick=odom.tick, t_ns=odom.t_ns, id=self.id, x=odom.x, y=odom.y,
                    theta=odom.theta, v=odom.v, w=odom.w, sent_ns=time.time_ns(),
                )
            )
        )
        sx, sy = self.sub_at
        if math.hypot(odom.x - sx, odom.y - sy) > self.margin / 2:
            self.resubscribe(odom.x, odom.y)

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
            delivered = self.radio.delivers()
            if not inbox.add(msg, delivered):  # off its tick, implausible, a jump, a second sender: counted there
                continue
            if delivered:  # an injected drop is a lost message: it stays out of the rx log, as on a lossy radio
                self.rx.add(msg, now_ns)
            else:
                self.drops.count("injected_drop")

    def drain_states(self) -> None:
        now = time.time_ns()
        for sub in self.cell_subs:
            self._drain(sub, now)

    # -- brain and publish
    def command(self, odom: protocol.Odometry, neighbours: list[protocol.RobotState], agents: list, seq: int) -> None:
        t0 = time.perf_counter_ns()
        d = self.brain.decide(odom, neighbours, agents)
        compute = time.perf_counter_ns() - t0
        run, rid, k, t_ns = self.run, self.id, odom.tick, odom.t_ns
        self.cmd_pub.put(
            protocol.encode(
                protocol.Command(
                    run=run, tick=k, t_ns=t_ns, id=rid, u=d.u, tau=d.tau, neighbours=d.neighbours,
                    neighbour_ticks=d.neighbour_ticks, obstacles=d.obstacles, theta_ref=d.theta_ref,
                    compute_ns=compute, sent_ns=time.time_ns(), seq=seq,
                )
            )
        )
        senders, ticks, ages = self.rx.flush()
        self.rx_pub.put(
            protocol.encode(protocol.RxLog(run=run, tick=k, t_ns=t_ns, id=rid, senders=senders, sender_ticks=ticks, age_ns=ages))
        )
        self.counters["states_rx"] += len(senders)
        self.counters["ticks"] += 1

    def health(self) -> None:
        msg = protocol.Health(
            run=self.run, tick=self.tick, t_ns=self.t_ns, node=f"robot{self.id}",
            counters={
                **self.counters, "cells": len(self.cells), **self.drops.counters,
                # CPU so far [ms]: the whole process, and the main thread alone (the rest is Zenoh's threads)
                "cpu_ms": round(time.process_time() * 1e3), "cpu_main_ms": round(time.thread_time() * 1e3),
            },
        )
        self.health_pub.put(protocol.encode(msg))

    # -- the two loops
    def lockstep_tick(self, odom: protocol.Odometry) -> None:
        k = odom.tick
        self.inbox.tick = k
        self.follow(odom)
        self.drain_betas(k)
        agents = self.agents_for(odom)
        self.drain_states()
        if k > 0 and self.expected:
            self._await_expected(k - 1)
        neighbours = self.inbox.take(k)
        self.command(odom, neighbours, agents, seq=k)
        # Next tick's safety net: who was close enough that it cannot have left our cells by then.
        near = self.R + self.margin / 4
        self.expected = {s.id for s in neighbours if math.hypot(s.x - odom.x, s.y - odom.y) < near}

    def _await_expected(self, tick: int) -> None:
        if self.inbox.heard(tick, self.expected):
            return
        deadline = time.monotonic() + STATE_WAIT_S
        self.counters["state_waits"] = self.counters.get("state_waits", 0) + 1
        while time.monotonic() < deadline:
            time.sleep(50e-6)  # bounded poll: a state already routed lands within microseconds
            self.drain_states()
            if self.inbox.heard(tick, self.expected):
                return
        self.drops.count("state_wait_timeout", f"tick {tick}: no state from {self.inbox.missing(tick, self.expected)}")

    def run_lockstep(self, stop: runner.StopSignals) -> None:
        last_health = time.monotonic()
        while not self.finished:
            sample = self.odom_sub.try_recv() or stop.recv(self.odom_sub)
            odom = self.take_odom(sample)
            if odom is None:
                continue
            if self.counters["ticks"] and not self.tick < odom.tick <= self.tick + ODOM_AHEAD:
                self.drops.count("odom_stale" if odom.tick <= self.tick else "odom_off_window", f"tick {odom.tick} after {self.tick}")
                continue
            self.tick, self.t_ns = odom.tick, odom.t_ns
            self.lockstep_tick(odom)
            now = time.monotonic()
            if now - last_health >= HEALTH_EVERY_S:
                self.health()
                last_health = now

    def realtime_step(self, odom: protocol.Odometry, seq: int) -> None:
        self.tick, self.t_ns = odom.tick, odom.t_ns
        self.inbox.t_ns = odom.t_ns
        # A beacon every control step, even while the world's tick stands still (its warm-up
        # holds t = 0): on a lossy radio a state sent once per tick may never arrive.
        self.follow(odom)
        self.drain_betas(odom.tick)
        agents = self.agents_for(odom)
        self.drain_states()
        self.command(odom, self.inbox.take(odom.t_ns), agents, seq=seq)
        self.counters["control_steps"] += 1

    def run_realtime(self, stop: runner.StopSignals) -> None:
        rt = self.scn.runtime
        period = 1.0 / (rt.control_hz * rt.time_scale)  # wall seconds
        odom: protocol.Odometry | None = None
        seq = 0
        # An odometry further ahead of ours than the world can have gone since is no world's.
        ahead, rate, odom_at = max(1, round(rt.stale_after * rt.world_hz)), 2 * rt.world_hz * rt.time_scale, 0.0
        self.counters.update(deadline_misses=0, control_steps=0)
        release = time.monotonic()
        last_health = release
        while not self.finished and not stop.requested:
            delay = release - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            while (sample := self.odom_sub.try_recv()) is not None:
                o = self.take_odom(sample)
                if o is not None and (odom is None or odom.tick < o.tick <= odom.tick + ahead + rate * (now - odom_at)):
                    odom, odom_at = o, now
            if odom is not None:
                self.realtime_step(odom, seq)
                seq += 1
            release += period
            now = time.monotonic()
            if now > release:  # finished after the next release: missed, skip what is past
                missed = int((now - release) // period) + 1
                if odom is not None:  # idle steps before the world's first odometry are nobody's deadline
                    self.counters["deadline_misses"] += missed
                release += (missed - 1) * period
            if now - last_health >= HEALTH_EVERY_S:
                self.health()
                last_health = now


def scenario_and_start(session: zenoh.Session, args: argparse.Namespace, node: Node) -> tuple[Scenario, protocol.Start]:
    """From the SCENARIO argument (offline use), else from the run's world (``nodes.spec``)."""
    if args.scenario is None:
        scn, start = spec.fetch(session, args.run, robot=args.id, timeout_s=args.start_timeout, stop=node.stop, drops=node.drops)
        return scn, start
    scn = load_scenario(args.scenario)
    if not 0 <= args.id < scn.robots:
        raise ScenarioError(f"--id {args.id}: the scenario has robots 0..{scn.robots - 1}")
    return scn, spec.start_of(initial_state(scn), args.id)


def main(conf: zenoh.Config, args: argparse.Namespace, node: Node) -> int:
    with open_session(conf) as session:
        scn, start = scenario_and_start(session, args, node)
        robot = Robot(session, scn, args.id, args.run, node, start, args.drop_states)
        node.log.info("robot %d of run %s (%s), %d cells", args.id, args.run, scn.runtime.mode, len(robot.cells))
        try:
            (robot.run_realtime if robot.realtime else robot.run_lockstep)(node.stop)
        except runner.Stopped:
            pass
        code = 130 if node.stop.requested and not robot.finished else 0
        node.log.info("exit at tick %d: %s; counters %s", robot.tick, robot.finished or "signal", {**robot.counters, **node.drops.counters})
        robot.health()
        robot.close()
        return code


def run(args: argparse.Namespace) -> int:
    if args.id < 0:
        raise ScenarioError(f"--id {args.id}: robot ids start at 0")
    return runner.run(args, f"robot{args.id}", main)
