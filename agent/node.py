"""``zflock agent --id I SCENARIO --run RUN``: one robot — its ``Brain`` between its Zenoh inputs and outputs.

Inputs: its ``odom`` (true state from the world), its ``beta`` (sensed obstacle agents, sent just
before the odometry), the ``state`` keys of the grid cells around it, the world's ``status``.
Outputs: its ``state`` (on its cell's key), ``cmd``, ``rx`` (the states it took in per tick) and
``health``; liveliness token ``alive/robot/<id>``.

Range limiting: the robot subscribes to ``state/<cx>/<cy>/*`` for the cells of
``keys.cells_in_range(x, y, R + subscribe_margin, cell_size)`` only, and re-subscribes (new cells
declared first, the old ones drained, then undeclared) once it has moved more than half the
margin from where it subscribed, so the router drops far robots' states; ``Brain`` then applies
the exact distance and hysteresis rule.

Lockstep: on odometry tick k the robot publishes its state k, then decides from exactly the
tick k-1 states (none at k = 0). Zenoh keeps each link's order and the world sends odometry k
only after every command of tick k-1, which its sender published after its state, so those
states are normally in already; as a safety net the robot waits (bounded) for a tick k-1 state
from every robot that was within R + margin/4 of it a tick before (one that cannot have left its
cells in one tick). Realtime: a control loop at control_hz (x time_scale per wall second) on its
own clock with the latest odometry and the latest neighbour states younger than stale_after;
a step finishing after the next release is a deadline miss.

Fault injection (``--drop-states P``): each received state message is dropped with probability P
(seeded) before the brain sees it, as a lossy radio would; counted as ``injected_drop``.
"""

from __future__ import annotations

import argparse
import logging
import math
import random
import time

import zenoh
from zflock.agent.brain import Brain
from zflock.layouts import initial_state

from zflock import keys, protocol
from zflock.config import Scenario, load_scenario
from zflock.errors import ProtocolError, ScenarioError
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session, zenoh_config
from zflock.nodes.runner import Drops, Stopped, StopSignals, Waker, probability, run_id, setup_logging, tick_congestion

STATE_WAIT_S = 1.0  # lockstep: longest wait for an expected neighbour state (a dead one never comes)
HEALTH_EVERY_S = 1.0
CHANNEL = 8192  # FifoChannel capacity: room for many ticks of states from one cell


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="built-in scenario name or TOML path")
    p.add_argument("--id", type=int, required=True, help="robot id, 0 .. N-1")
    p.add_argument("--run", required=True, type=run_id, help="run id")
    p.add_argument(
        "--drop-states", type=probability, default=0.0, metavar="P",
        help="fault injection: drop each received state message with probability P (seeded; default 0)",
    )
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


class Robot:
    def __init__(
        self, session: zenoh.Session, scn: Scenario, rid: int, run: str, drops: Drops, log: logging.Logger, drop_states: float = 0.0
    ) -> None:
        self.s = session
        self.scn = scn
        self.id = rid
        self.run = run
        self.n = scn.robots
        self.drops = drops
        self.log = log
        self.brain = Brain(rid, scn)
        self.dec = protocol.decoder()
        rt = scn.runtime
        self.R = scn.params.R
        self.margin = rt.subscribe_margin
        self.radius = self.R + rt.subscribe_margin
        self.cell_size = rt.cell_size
        self.realtime = rt.mode == "realtime"
        self.stale_ns = round(rt.stale_after * 1e9)  # simulated
        self.drop_p = drop_states
        self.rng = random.Random(f"zflock-drop:{scn.seed}:{rid}")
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
        self.finished = ""  # why the run ended for this robot ("" while it goes on)
        self.status_dec = protocol.decoder()  # the status callback's own: it runs on a Zenoh thread
        self.status_sub = session.declare_subscriber(keys.status(run), drops.guard(self._on_status, "status"))
        self.world_alive = session.liveliness().declare_subscriber(
            keys.alive_node(run, "world"), drops.guard(self._on_world_alive, "world_alive")
        )
        self.counters: dict[str, int] = {"ticks": 0, "states_rx": 0, "resubscriptions": 0}
        # lockstep: states by tick, then sender; None marks a state that arrived and was dropped (fault injection)
        self.by_tick: dict[int, dict[int, protocol.RobotState | None]] = {}
        self.expected: set[int] = set()
        self.latest: dict[int, protocol.RobotState] = {}  # realtime: newest state per sender
        self.betas: dict[int, list[protocol.ProjectionAgent]] = {}
        self.rx_senders: list[int] = []
        self.rx_ticks: list[int] = []
        self.rx_age: list[int] = []
        self.tick = 0
        self.t_ns = 0
        st = initial_state(scn)  # subscribe where the scenario puts us, before telling the world we are alive
        self.resubscribe(float(st.x[rid]), float(st.y[rid]))
        self.token = session.liveliness().declare_token(keys.alive_robot(run, rid))

    # -- world events (callback threads): set a flag, wake the main loop with an empty local odometry
    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            msg = protocol.decode(self.status_dec, sample.payload.to_bytes(), run=self.run)
        except ProtocolError as exc:
            self.drops.count("status_invalid", str(exc))
            return
        if isinstance(msg, protocol.WorldStatus) and msg.state in ("done", "aborted"):
            self.finished = f"world {msg.state}" + (f": {msg.reason}" if msg.reason else "")
            self.waker.wake()

    def _on_world_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            self.finished = "world gone"
            self.waker.wake()

    def close(self) -> None:
        """Before the session closes: no callback may touch it any more."""
        self.waker.close()
        self.status_sub.undeclare()
        self.world_alive.undeclare()

    # -- subscriptions
    def resubscribe(self, x: float, y: float) -> None:
        want = keys.cells_in_range(x, y, self.radius, self.cell_size)
        for c in want - self.cells.keys():  # new ones first: no gap in coverage
            self.cells[c] = self.s.declare_subscriber(keys.state_cell(self.run, c), zenoh.handlers.FifoChannel(CHANNEL))
        for c in self.cells.keys() - want:
            sub = self.cells.pop(c)
            self._drain_one(sub, time.time_ns())  # what it already holds is still valid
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

    # -- intake
    def take_odom(self, sample: zenoh.Sample) -> protocol.Odometry | None:
        payload = sample.payload.to_bytes()
        if not payload:
            return None  # our own wake-up
        try:
            msg = protocol.decode(self.dec, payload, run=self.run, robots=self.n)
        except ProtocolError as exc:
            self.drops.count("odom_invalid", str(exc))
            return None
        if not isinstance(msg, protocol.Odometry) or msg.id != self.id:
            self.drops.count("odom_wrong", f"{type(msg).__name__} id {getattr(msg, 'id', None)}")
            return None
        return msg

    def drain_betas(self, tick: int) -> None:
        while (sample := self.beta_sub.try_recv()) is not None:
            try:
                msg = protocol.decode(self.dec, sample.payload.to_bytes(), run=self.run, robots=self.n)
            except ProtocolError as exc:
                self.drops.count("beta_invalid", str(exc))
                continue
            if not isinstance(msg, protocol.ProjectionAgents) or msg.id != self.id:
                self.drops.count("beta_wrong", type(msg).__name__)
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

    def _drain_one(self, sub: zenoh.Subscriber, now_ns: int) -> None:
        dec, run, n, me = self.dec, self.run, self.n, self.id
        while (sample := sub.try_recv()) is not None:
            try:
                msg = protocol.decode(dec, sample.payload.to_bytes(), run=run, robots=n)
            except ProtocolError as exc:
                self.drops.count("state_invalid", str(exc))
                continue
            if type(msg) is not protocol.RobotState:
                self.drops.count("state_wrong_type", type(msg).__name__)
                continue
            key = str(sample.key_expr)
            if msg.id == me or not key.endswith(f"/{msg.id}"):
                self.drops.count("state_wrong_id", f"{key} carries id {msg.id}")
                continue
            keep = not (self.drop_p and self.rng.random() < self.drop_p)
            if keep:  # an injected drop is a lost message: it stays out of the rx log, as on a lossy radio
                self.rx_senders.append(msg.id)
                self.rx_ticks.append(msg.tick)
                self.rx_age.append(now_ns - msg.sent_ns)
            else:
                self.drops.count("injected_drop")
            if self.realtime:
                if msg.t_ns - self.t_ns > self.stale_ns:
                    self.drops.count("state_future", f"robot {msg.id} at t_ns {msg.t_ns}, we are at {self.t_ns}")
                    continue
                old = self.latest.get(msg.id)
                if keep and (old is None or msg.tick >= old.tick):
                    self.latest[msg.id] = msg
            elif abs(msg.tick - self.tick) > 1:  # in lockstep only ticks k-1 and k can be on the wire
                self.drops.count("state_off_tick", f"robot {msg.id} tick {msg.tick} at tick {self.tick}")
            else:
                self.by_tick.setdefault(msg.tick, {})[msg.id] = msg if keep else None

    def drain_states(self) -> None:
        now = time.time_ns()
        for sub in self.cell_subs:
            self._drain_one(sub, now)

    # -- outputs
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
        self.rx_pub.put(
            protocol.encode(
                protocol.RxLog(run=run, tick=k, t_ns=t_ns, id=rid, senders=self.rx_senders, sender_ticks=self.rx_ticks, age_ns=self.rx_age)
            )
        )
        self.counters["states_rx"] += len(self.rx_senders)
        self.rx_senders, self.rx_ticks, self.rx_age = [], [], []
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
        self.follow(odom)
        self.drain_betas(k)
        agents = self.agents_for(odom)
        self.drain_states()
        if k > 0 and self.expected:
            self._await_expected(k - 1)
        held = self.by_tick.pop(k - 1, {}) if k > 0 else {}
        for t in [t for t in self.by_tick if t < k]:
            self.drops.count("state_stale", f"{len(self.by_tick[t])} states of tick {t} at tick {k}", len(self.by_tick.pop(t)))
        neighbours = [s for s in held.values() if s is not None]
        self.command(odom, neighbours, agents, seq=k)
        # Next tick's safety net: who was close enough that it cannot have left our cells by then.
        near = self.R + self.margin / 4
        self.expected = {s.id for s in neighbours if math.hypot(s.x - odom.x, s.y - odom.y) < near}

    def _await_expected(self, tick: int) -> None:
        got = self.by_tick.get(tick, {})
        if self.expected <= got.keys():
            return
        deadline = time.monotonic() + STATE_WAIT_S
        self.counters["state_waits"] = self.counters.get("state_waits", 0) + 1
        while time.monotonic() < deadline:
            time.sleep(50e-6)  # bounded poll: a state already routed lands within microseconds
            self.drain_states()
            got = self.by_tick.get(tick, {})
            if self.expected <= got.keys():
                return
        self.drops.count("state_wait_timeout", f"tick {tick}: no state from {sorted(self.expected - got.keys())}")

    def run_lockstep(self, stop: StopSignals) -> None:
        last_health = time.monotonic()
        while not self.finished:
            sample = self.odom_sub.try_recv() or stop.recv(self.odom_sub)
            odom = self.take_odom(sample)
            if odom is None:
                continue
            if self.counters["ticks"] and odom.tick <= self.tick:
                self.drops.count("odom_stale", f"tick {odom.tick} after {self.tick}")
                continue
            self.tick, self.t_ns = odom.tick, odom.t_ns
            self.lockstep_tick(odom)
            now = time.monotonic()
            if now - last_health >= HEALTH_EVERY_S:
                self.health()
                last_health = now

    def run_realtime(self, stop: StopSignals) -> None:
        rt = self.scn.runtime
        period = 1.0 / (rt.control_hz * rt.time_scale)  # wall seconds
        odom: protocol.Odometry | None = None
        seq = 0
        self.counters.update(deadline_misses=0, control_steps=0)
        release = time.monotonic()
        last_health = release
        while not self.finished and not stop.requested:
            delay = release - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            while (sample := self.odom_sub.try_recv()) is not None:
                o = self.take_odom(sample)
                if o is not None and (odom is None or o.tick > odom.tick):
                    odom = o
            if odom is not None:
                self.tick, self.t_ns = odom.tick, odom.t_ns
                # A beacon every control step, even while the world's tick stands still (its warm-up
                # holds t = 0): on a lossy radio a state sent once per tick may never arrive.
                self.follow(odom)
                self.drain_betas(odom.tick)
                agents = self.agents_for(odom)
                self.drain_states()
                fresh = []
                for j in list(self.latest):
                    s = self.latest[j]
                    if odom.t_ns - s.t_ns > self.stale_ns:
                        del self.latest[j]  # also bounds the table as robots pass by
                    else:
                        fresh.append(s)
                self.command(odom, fresh, agents, seq=seq)
                self.counters["control_steps"] += 1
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


def main(conf: zenoh.Config, args: argparse.Namespace, stop: StopSignals) -> int:
    scn = load_scenario(args.scenario)
    if not 0 <= args.id < scn.robots:
        raise ScenarioError(f"--id {args.id}: the scenario has robots 0..{scn.robots - 1}")
    log = setup_logging(f"robot{args.id}")
    drops = Drops(log)
    with open_session(conf) as session:
        robot = Robot(session, scn, args.id, args.run, drops, log, args.drop_states)
        log.info("robot %d of run %s (%s), %d cells", args.id, args.run, scn.runtime.mode, len(robot.cells))
        try:
            (robot.run_realtime if robot.realtime else robot.run_lockstep)(stop)
        except Stopped:
            pass
        code = 130 if stop.requested and not robot.finished else 0
        log.info("exit at tick %d: %s; counters %s", robot.tick, robot.finished or "signal", {**robot.counters, **drops.counters})
        robot.health()
        robot.close()
        return code


def run(args: argparse.Namespace) -> int:
    stop = StopSignals()
    return main(zenoh_config(args), args, stop)
