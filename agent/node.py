"""``zflock agent --id I --run RUN [-e ENDPOINT] [SCENARIO]``: one robot — its ``Brain`` between its Zenoh inputs and outputs.

Both timing modes loop: receive (``Intake``) -> inbox (``agent.inbox``) -> brain (``Brain.decide``,
the pure laws) -> publish. In: its ``odom`` (true state from the world), its ``beta`` (obstacle
agents, sent just before the odometry), the ``state`` keys of the grid cells around it, the
world's ``status``. Out: its ``state`` (on its cell's key), ``cmd`` (with the states it took in
since the last one, ``Command.rx_*``), ``health``; liveliness token ``alive/robot/<id>``. Without
a SCENARIO file it asks the world for the scenario and its start (``zflock.nodes.spec``): it needs
nothing but the endpoint.

Its inputs — subscriptions limited to communication range, intake, inbox — are ``agent.receive``.
Timing (ARCHITECTURE.md, "Information model"): in lockstep, on odometry tick k the robot
publishes its state k, then decides from exactly the tick k-1 states, waiting (bounded) for a
state from every robot that was within R + margin/4 of it a tick before, in case Zenoh has not
delivered it yet. In realtime it runs its own control loop at control_hz (x time_scale per wall
second) with the latest odometry and neighbour states younger than stale_after; a step finishing
after the next release is a deadline miss. Tick 0's command uses the tick-0 states of exactly its
G(0) neighbours (rule 1 on X_0, which it knows), waited for (bounded) likewise.

A lost world (its token confirmed gone, or no odometry for ``silent_s``) is waited out for
``runtime.run_timeout`` wall s (``agent.ending``): realtime keeps its loop and commands
``brain.braking`` (also while its odometry is older than the stale window); lockstep waits, and
sends its last command again if the world comes back at that tick (``LastCommand``). Lockstep
takes an odometry over ODOM_AHEAD ticks ahead (the world went on without it) only after
REJOIN_GAP_S without any and with the world's token there, and then forgets its graph; never one
from the past. Health counts ``world_wait``, ``rejoins``, ``brake_steps``, ``cmd_resent``.
"""

from __future__ import annotations

import argparse
import math
import threading
import time

import zenoh

from zflock import keys, protocol
from zflock.agent.brain import Brain, braking
from zflock.agent.ending import Ending, LastCommand
from zflock.agent.receive import Receiver
from zflock.config import Scenario, load_scenario
from zflock.errors import ProtocolError, ScenarioError
from zflock.layouts import initial_neighbours_of, initial_state
from zflock.nodes import runner, spec
from zflock.nodes.runner import Node, Waker, probability, run_id, tick_congestion
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session

STATE_WAIT_S = 1.0  # lockstep: longest wait for an expected neighbour state (a dead one never comes)
ODOM_AHEAD = 2  # lockstep: an odometry more ticks ahead of ours than this is no world's
ASK_WORLD_S = 1.0  # confirming an end: the wait for the world's liveliness token
HEALTH_EVERY_S = 1.0
WAKE_EVERY_S = 0.5  # lockstep: the blocked loop wakes this often (a lost world's timeout, health)
SILENT_S = 2.0  # realtime: no odometry this long [wall s] and the world counts as lost (at least the stale window)
REJOIN_GAP_S = 2.0  # lockstep: an odometry beyond ODOM_AHEAD is a rejoin only after this long without any


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="built-in name or TOML path (default: ask the run's world for it)")
    p.add_argument("--id", type=int, required=True, help="robot id, 0 .. N-1")
    p.add_argument("--run", required=True, type=run_id, help="run id")
    p.add_argument("--drop-states", type=probability, default=0.0, metavar="P", help="fault injection: drop each received state with probability P (seeded)")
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
        self.recv = Receiver(session, scn, rid, run, self.drops, drop_states)  # subscriptions, intake, inbox
        self.ending = Ending(scn, self.drops)  # which news of the run's end to believe
        self.last_cmd = LastCommand()
        rt = scn.runtime
        self.R = scn.params.R
        self.margin = rt.subscribe_margin
        self.cell_size = rt.cell_size
        self.realtime = rt.mode == "realtime"
        self.inbox = self.recv.inbox
        self.congestion = tick_congestion(rt.mode)
        remote = zenoh.Locality.REMOTE
        self.cmd_pub = session.declare_publisher(keys.cmd(run, rid), congestion_control=self.congestion, allowed_destination=remote)
        self.health_pub = session.declare_publisher(keys.health(run, f"robot{rid}"), allowed_destination=remote)
        self.state_pub: zenoh.Publisher | None = None
        self.state_cell: keys.Cell | None = None
        self.waker = Waker(session, keys.odom(run, rid))
        self.tick = 0  # before the status callback below can read it
        self.t_ns = 0
        self.status_intake = protocol.Intake(run)  # the status callback's own: it runs on a Zenoh thread
        self.status_sub = session.declare_subscriber(keys.status(run), self.drops.guard(self._on_status, "status"))
        self.world_alive = session.liveliness().declare_subscriber(
            keys.alive_node(run, "world"), self.drops.guard(self._on_world_alive, "world_alive")
        )
        self.counters: dict[str, int] = {"ticks": 0, "states_rx": 0, "rejoins": 0}
        # Lockstep: whose tick k-1 state the next command waits for; the first (tick 0) waits for
        # the tick-0 states of its G(0) neighbours, which X_0 tells.
        self.expected: set[int] = initial_neighbours_of(scn, initial_state(scn), rid) if not self.realtime else set()
        self.odom_at: float | None = None  # monotonic time of the last odometry taken
        # Realtime: no odometry for the stale window [wall s] and we brake (the world refuses our
        # commands by then anyway); for silent_s and the world counts as lost (lockstep: past the
        # world's own wait for a slow robot), not for a hiccup of a loaded machine.
        self.brake_after_s = rt.stale_after / rt.time_scale
        self.silent_s = max(SILENT_S, self.brake_after_s) if self.realtime else rt.robot_timeout + STATE_WAIT_S
        self._asked_at = -math.inf  # lockstep: when we last asked for the world's token to rejoin
        self._stop_wakes = threading.Event()
        if not self.realtime:
            threading.Thread(target=self._wakes, daemon=True, name="wakes").start()
        self.recv.resubscribe(start.x, start.y)  # where we are, before telling the world we are alive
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

    def _wakes(self) -> None:
        while not self._stop_wakes.wait(WAKE_EVERY_S):
            try:
                self.waker.wake()
            except zenoh.ZError:  # the session went without close(): nothing left to wake
                return

    def world_present(self) -> bool:
        """Main thread only: asks Zenoh whether the world's token is there (at most ASK_WORLD_S)."""
        replies = self.s.liveliness().get(keys.alive_node(self.run, "world"), timeout=ASK_WORLD_S)
        return any(r.ok is not None for r in replies)

    @property
    def finished(self) -> str:
        """Why the run ended for this robot ("" while it goes on); an end that needs confirming is
        confirmed here, and a lost world's wait is begun and timed out here."""
        now = time.monotonic()
        waiting = self.ending.waiting
        if self.ending.to_confirm:
            self.ending.confirm(self.world_present(), now)
        if self.odom_at is not None and now - self.odom_at > self.silent_s:
            self.ending.lose(now)
        if self.ending.waiting and not waiting:
            self.log.warning("world lost at tick %d: waiting up to %g s for it (run_timeout)", self.tick, self.ending.run_timeout)
        self.ending.expire(now)
        return self.ending.finished

    def heard_world(self, now: float, tick: int) -> None:
        """An odometry (of ``tick``) was taken: the world is there (again)."""
        if self.ending.waiting:
            self.log.warning("world back at tick %d after %.1f s", tick, now - self.ending.lost_at)
            self.ending.back()
        self.odom_at = now

    def close(self) -> None:
        """Before the session closes: no callback may touch it any more."""
        self._stop_wakes.set()
        self.waker.close()
        self.status_sub.undeclare()
        self.world_alive.undeclare()

    # -- publish our state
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
        if self.recv.moved_from_subscription(odom.x, odom.y):
            self.recv.resubscribe(odom.x, odom.y)

    # -- brain and publish
    def command(self, odom: protocol.Odometry, neighbours: list[protocol.RobotState], agents: list, seq: int) -> None:
        t0 = time.perf_counter_ns()
        d = self.brain.decide(odom, neighbours, agents)
        compute = time.perf_counter_ns() - t0
        if d.clamped:  # the robust controller cut a command to the theorem's bounds (agent/robust.py)
            self.counters["clamped"] = self.counters.get("clamped", 0) + 1
        senders, ticks, ages = self.recv.rx.flush()
        payload = protocol.encode(
            protocol.Command(
                run=self.run, tick=odom.tick, t_ns=odom.t_ns, id=self.id, u=d.u, tau=d.tau, neighbours=d.neighbours,
                neighbour_ticks=d.neighbour_ticks, obstacles=d.obstacles, theta_ref=d.theta_ref, compute_ns=compute,
                sent_ns=time.time_ns(), seq=seq, rx_senders=senders, rx_sender_ticks=ticks, rx_age_ns=ages,
            )
        )
        self.cmd_pub.put(payload)
        self.last_cmd.keep(odom, payload)
        self.counters["states_rx"] += len(senders)
        self.counters["ticks"] += 1

    def brake(self, odom: protocol.Odometry, seq: int) -> None:
        """Realtime with the world lost: the braking command (``brain.braking``), no state, no law."""
        u, tau = braking(odom.v, odom.w, self.scn)
        cmd = protocol.Command(run=self.run, tick=odom.tick, t_ns=odom.t_ns, id=self.id, u=u, tau=tau, theta_ref=odom.theta, sent_ns=time.time_ns(), seq=seq)
        self.cmd_pub.put(protocol.encode(cmd))
        self.counters["brake_steps"] = self.counters.get("brake_steps", 0) + 1

    def all_counters(self) -> dict[str, int]:
        return {**self.counters, "resubscriptions": self.recv.resubscriptions, "world_wait": self.ending.waits}

    def health(self) -> None:
        msg = protocol.Health(
            run=self.run, tick=self.tick, t_ns=self.t_ns, node=f"robot{self.id}",
            counters={
                **self.all_counters(), "cells": len(self.recv.cells), **self.drops.counters,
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
        self.recv.drain_betas(k)
        agents = self.recv.agents_for(odom)
        self.recv.drain_states()
        if k > 0 and self.counters["ticks"] == 0:
            self.expected = set()  # a robot (re)started mid-run cannot have tick k-1 states to wait for
        if self.expected:
            self._await_expected(max(k - 1, 0))
        if k == 0:  # the paper's start: the tick-0 states, kept in the inbox for tick 1's command too
            neighbours = [s for s in self.inbox.by_tick.get(0, {}).values() if s is not None]
        else:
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
            self.recv.drain_states()
            if self.inbox.heard(tick, self.expected):
                return
        self.drops.count("state_wait_timeout", f"tick {tick}: no state from {self.inbox.missing(tick, self.expected)}")

    def run_lockstep(self, stop: runner.StopSignals) -> None:
        last_health = time.monotonic()
        while not self.finished:
            sample = self.recv.odom_sub.try_recv() or stop.recv(self.recv.odom_sub)  # woken every WAKE_EVERY_S
            odom = self.recv.take_odom(sample)
            now = time.monotonic()
            if odom is not None and self.lockstep_takes(odom, now):
                self.tick, self.t_ns = odom.tick, odom.t_ns
                self.lockstep_tick(odom)
                now = time.monotonic()
            if now - last_health >= HEALTH_EVERY_S:
                self.health()
                last_health = now

    def lockstep_takes(self, odom: protocol.Odometry, now: float) -> bool:
        """Is ``odom`` the next tick (or a rejoin after a real gap)? Anything else is a counted drop."""
        if not self.counters["ticks"] or self.tick < odom.tick <= self.tick + ODOM_AHEAD:
            self.heard_world(now, odom.tick)
            return True
        gap = now - (self.odom_at if self.odom_at is not None else now)
        if odom.tick > self.tick and gap > REJOIN_GAP_S and now - self._asked_at > ASK_WORLD_S:
            self._asked_at = now  # one question per ASK_WORLD_S: a flood of far odometry cannot stall us
            if self.world_present():
                self.log.warning("rejoining at tick %d after tick %d (%.1f s without odometry)", odom.tick, self.tick, gap)
                self.brain.reset()  # the graph and expectations of long ago are no one's now
                self.expected = set()
                self.counters["rejoins"] += 1
                self.heard_world(now, odom.tick)
                return True
        if odom.tick == self.tick and (again := self.last_cmd.again(odom, now)) is not None:
            self.cmd_pub.put(again)  # a restarted world at the tick we commanded: the same command
            self.counters["cmd_resent"] = self.counters.get("cmd_resent", 0) + 1
            return False
        self.drops.count("odom_stale" if odom.tick <= self.tick else "odom_off_window", f"tick {odom.tick} after {self.tick}")
        return False

    def realtime_step(self, odom: protocol.Odometry, seq: int) -> None:
        self.tick, self.t_ns = odom.tick, odom.t_ns
        self.inbox.t_ns = odom.t_ns
        # A beacon every control step, even while the world's tick stands still (its warm-up
        # holds t = 0): on a lossy radio a state sent once per tick may never arrive.
        self.follow(odom)
        self.recv.drain_betas(odom.tick)
        agents = self.recv.agents_for(odom)
        self.recv.drain_states()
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
            while (sample := self.recv.odom_sub.try_recv()) is not None:
                o = self.recv.take_odom(sample)
                # The window widens with the time since our last odometry: after a gap the world's
                # clock is further on (a healed partition), never behind.
                if o is not None and (odom is None or odom.tick < o.tick <= odom.tick + ahead + rate * (now - odom_at)):
                    if self.ending.waiting:  # back after a lost world: the old graph is no one's now
                        self.brain.reset()
                        self.counters["rejoins"] += 1
                    odom, odom_at = o, now
                    self.heard_world(now, o.tick)
                elif o is not None and o.tick == odom.tick and not self.ending.waiting:
                    odom_at = self.odom_at = now  # the world re-sends a tick it holds (its warm-up): it is there
            if odom is not None and (self.ending.waiting or now - odom_at > self.brake_after_s):
                self.brake(odom, seq)
                seq += 1
            elif odom is not None:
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
        node.log.info("robot %d of run %s (%s), %d cells", args.id, args.run, scn.runtime.mode, len(robot.recv.cells))
        try:
            (robot.run_realtime if robot.realtime else robot.run_lockstep)(node.stop)
        except runner.Stopped:
            pass
        code = 130 if node.stop.requested and not robot.finished else 0
        node.log.info("exit at tick %d: %s; counters %s", robot.tick, robot.finished or "signal", {**robot.all_counters(), **node.drops.counters})
        robot.health()
        robot.close()
        return code


def run(args: argparse.Namespace) -> int:
    if args.id < 0:
        raise ScenarioError(f"--id {args.id}: robot ids start at 0")
    return runner.run(args, f"robot{args.id}", main)
