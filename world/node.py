"""``zflock world SCENARIO --run RUN``: the world process — true state, clock, physics, obstacle agents.

Per tick k it sends robot i its projection agents (``beta``, only when it senses an obstacle)
and then its ``odom`` (true state X_k[i] and the commands applied over the last step), takes
each live robot's ``cmd``, publishes the ``graph`` of the commands' neighbour lists, clips with
``physics.apply_limits`` and integrates ``physics.rk4_step`` (all of it ``world.tick``, which
``zflock sim`` shares). ``status`` goes waiting -> running -> done (or aborted), re-published
whenever the set of live robots changes. It parses the scenario once and serves it
(``nodes.spec.serve``) to its end, with robot I's current true state on ``?id=I``. Every
command goes through one ``protocol.Intake`` and ``nodes.plausibility`` (realtime: its
``CommandGate`` too); a refused one is counted as ``cmd_<reason>``, per sender as well.

A robot is a liveliness token (``keys.alive_robot``) that has commanded (``world.members``); one
that dies (its token's DELETE arrives within milliseconds) or, in lockstep, sends no command
within ``runtime.robot_timeout`` is dropped from the wait. A robot without a fresh command (none
at this tick in lockstep; realtime: its latest older than ``runtime.brake_after``, at least the
``CommandGate``'s window) is braked (``tick.world_commands``): its body comes to rest, the graph
lists it in ``braked``, and its odometry goes on, so a restarted process picks up there. With
``--checkpoint`` every published tick's state is saved; ``--resume`` (a restarted world) starts
from it: the robots send their command of that tick again and the run goes on (``world.checkpoint``).

Lockstep: tick 0 starts once every robot (and the recorder, unless ``--no-recorder``) is alive;
then tick k+1 starts only when every live robot's command for tick k is in. The wait is a
blocking ``recv`` on the command channel: a liveliness change (or a one-second watchdog) wakes
it with an empty local sample on the ``robot/wake/cmd`` key, so no polling burns the CPU the
robots need. Realtime: after a warm-up at X_0 (the clock held until every robot commands with
the neighbours it should have heard, at most ``realtime.WARM_UP_S``), steps of 1/world_hz simulated seconds
at world_hz x time_scale per wall second with the latest command of each robot, its beta and
odometry sent at the robots' control rate (every ``realtime.odometry_every`` ticks); nothing waits.
"""

from __future__ import annotations

import argparse
import threading
import time
from functools import partial
from pathlib import Path

import zenoh

from zflock import keys, protocol
from zflock.config import Scenario, load_scenario
from zflock.errors import CheckpointError, ProtocolError
from zflock.layouts import State, initial_state
from zflock.nodes import runner, spec
from zflock.nodes.plausibility import CommandGate, Plausible, claimed_robot
from zflock.nodes.runner import Node, Stopped, Waker, run_id, tick_congestion
from zflock.world import checkpoint, realtime, tick
from zflock.world.members import Braking, Liveness, Members, barrier_take
from zflock.world.tick import tick_time_ns
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session

WAKE = "wake"  # robot id chunk of the world's local wake-up key (never a number, so never a robot)
STATUS_EVERY_S = 0.1  # progress status while running [wall s]
HEALTH_EVERY_S = 1.0
WATCHDOG_S = 1.0  # a waiting world wakes this often to log who it waits for
DONE_LINGER_S = 5.0  # after done: re-announce until robots and recorder have left, at most this long
RESUME_GRACE_S = 2.0  # a resumed world starts after this long even if a robot's token is missing (it may be dead)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="built-in scenario name or TOML path")
    p.add_argument("--run", required=True, type=run_id, help="run id (one key chunk: A-Z a-z 0-9 _ . -)")
    p.add_argument("--no-recorder", action="store_true", help="start without waiting for a recorder")
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S", help="abort if the robots are not all alive after S wall seconds (default 120)")
    p.add_argument("--checkpoint", type=Path, metavar="PATH", help="write the state of every published tick here (world.checkpoint)")
    p.add_argument("--resume", action="store_true", help="a restarted world: start at --checkpoint's tick, not at X_0")
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


class World:
    """The world of run ``run``: its Zenoh declarations, the true state, and the two clocks."""

    def __init__(self, session: zenoh.Session, scn: Scenario, run: str, node: Node, ckpt: Path | None = None, resume: bool = False) -> None:
        self.s = session
        self.scn = scn
        self.run = run
        self.n = scn.robots
        self.drops = drops = node.drops
        self.log = node.log
        self.stop = node.stop
        self.realtime = scn.runtime.mode == "realtime"
        # Realtime integrates at world_hz; lockstep at the scenario's dt.
        self.dt = 1.0 / scn.runtime.world_hz if self.realtime else scn.timing.dt
        self.ticks = round(scn.timing.duration / self.dt)
        self.tick = 0
        self.t_ns = 0
        # The latest true state the loop produced (X_0 until the run starts). The scenario
        # queryable's callback thread reads it: the loop only ever replaces it, never mutates it.
        self.state: State = initial_state(scn)
        self.applied = tick.nothing_applied(self.n)  # over the step that led to ``state``
        self.ckpt = checkpoint.Writer(ckpt, run, scn) if ckpt is not None and not resume else None
        self.start_tick = 0  # a resumed world's first tick: its checkpoint's
        if resume:
            self.start_tick, self.t_ns, self.state, self.applied = checkpoint.read(ckpt, run, scn, self.ticks)
            self.tick = self.start_tick
            self.ckpt = checkpoint.Writer(ckpt, run, scn)  # after reading: it writes the slots over
        self.spec_q = spec.serve(session, run, scn, self.current_state, drops)
        self.intake = protocol.Intake(run, self.n, len(scn.obstacles))
        self.plausible = Plausible(scn)
        rt = scn.runtime
        self.gate = CommandGate(max(1, round(rt.stale_after / self.dt)), rt.control_hz * rt.time_scale)
        self.brake_window = max(self.gate.window, round(rt.brake_after / self.dt))
        self.robot_timeout = rt.robot_timeout
        self.obstacles = tick.Obstacles(scn)
        self.live = Liveness(self.n)
        self.members = Members()
        self.braking = Braking()
        self.running = False
        self.last_cmds: dict[int, protocol.Command] = {}  # lockstep: applied at the last tick (to spot a second sender late)
        cc = tick_congestion(scn.runtime.mode)
        self.odom_pub = [session.declare_publisher(keys.odom(run, i), congestion_control=cc) for i in range(self.n)]
        self.beta_pub = [session.declare_publisher(keys.beta(run, i), congestion_control=cc) for i in range(self.n)]
        self.graph_pub = session.declare_publisher(keys.graph(run), congestion_control=cc)
        # Status too: it is re-published every STATUS_EVERY_S and the end until the robots leave, and in
        # realtime one BLOCK message to a starved robot stalls the router's reading of our link.
        self.status_pub = session.declare_publisher(keys.status(run), congestion_control=cc)
        self.health_pub = session.declare_publisher(keys.health(run, "world"))
        self.waker = Waker(session, keys.cmd(run, WAKE))
        # A ring drops the oldest when full: a flood costs us samples, never a stalled Zenoh thread.
        self.cmd_sub = session.declare_subscriber(keys.cmd(run, "*"), zenoh.handlers.RingChannel(max(65536, 64 * self.n)))
        self.alive_sub = session.liveliness().declare_subscriber(
            f"{keys.run_prefix(run)}/alive/**", drops.guard(self._on_alive, "alive"), history=True
        )
        self.token = session.liveliness().declare_token(keys.alive_node(run, "world"))
        self.counters: dict[str, int] = {"ticks": 0, "cmds": 0, "deaths": 0, "births": 0}
        self._stop_watchdog = threading.Event()
        self._last_status = self._last_health = 0.0

    def current_state(self) -> State:
        """The latest true state, for the scenario queryable (called from Zenoh's thread)."""
        return self.state

    # -- liveliness and wake-ups
    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.live.events.put((sample.kind, str(sample.key_expr)))
        self.waker.wake()

    def _watchdog(self) -> None:
        while not self._stop_watchdog.wait(WATCHDOG_S):
            self.waker.wake()

    # -- publishing
    def status(self, state: str, reason: str = "") -> None:
        msg = protocol.WorldStatus(
            run=self.run, tick=self.tick, t_ns=self.t_ns, state=state, ticks=self.ticks,
            alive=self.members.alive(self.live.robots, self.running), wall_ns=time.time_ns(), reason=reason,
        )
        self.status_pub.put(protocol.encode(msg))

    def health(self) -> None:
        msg = protocol.Health(
            run=self.run, tick=self.tick, t_ns=self.t_ns, node="world", counters={**self.counters, **self.drops.counters}
        )
        self.health_pub.put(protocol.encode(msg))

    def publish_tick(self) -> None:
        """beta (sensing robots) then odom, for every robot, live or not (a dead robot's body still moves)."""
        st, applied = self.state, self.applied
        betas, odoms = tick.robot_messages(self.run, self.tick, self.t_ns, st, applied, self.obstacles.sense(st, applied.u))
        # Saved before any robot can see the tick: a world killed while publishing resumes at it, which
        # a robot that saw it answers again (its last command) and one that did not takes as new. Saved
        # after, a robot already at tick k would be asked for k - 1, which it no longer answers.
        if self.ckpt is not None:
            self.ckpt.write(self.tick, self.t_ns, st, applied)
        enc = protocol.encode
        for i, odom in enumerate(odoms):
            beta = betas.get(i)
            if beta is not None:
                self.beta_pub[i].put(enc(beta))
            self.odom_pub[i].put(enc(odom))

    # -- commands
    def take(self, sample: zenoh.Sample) -> protocol.Command | None:
        """A valid command from a sample, or None (a wake-up, or a drop counted as ``cmd_<reason>``)."""
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if not payload and key == self.waker.key:
            return None
        try:
            msg = self.intake.take(key, payload)
            self.plausible.command(msg)
        except ProtocolError as exc:
            self.drops.count(f"cmd_{exc.reason}", f"{key[:200]}: {exc}", sender=claimed_robot(key, self.n))
            return None
        self.counters["cmds"] += 1
        return msg

    def _apply_liveness(self) -> tuple[set[int], set[int]]:
        born, died = self.live.apply(self.log)
        self.counters["births"] += len(born)
        self.counters["deaths"] += len(died)
        for i in died:
            self.members.gone(i)
            self.gate.forget(i)
        if born or died:
            self.status("running")  # at once, so that who watches the run sees a death within milliseconds
        return born, died

    def _commanded(self, rid: int) -> None:
        """A valid command from a token: it is a robot (again)."""
        back = rid in self.members.timed_out
        if self.members.commanded(rid):
            if back:
                self.log.warning("robot %d commands again after its timeout", rid)
            self.status("running")

    def _time_out(self, rids: set[int], k: int) -> None:
        """Lockstep: no command within robot_timeout: dead (braked) until it commands again."""
        self.log.warning("tick %d: robots %s sent no command within %g s: declared dead", k, sorted(rids), self.robot_timeout)
        for i in rids:
            self.drops.count("robot_timeout", f"robot {i} at tick {k}", sender=i)
        self.members.time_out(rids)
        self.status("running")

    # -- start
    def wait_for_start(self, need_recorder: bool, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        resumed_by = time.monotonic() + RESUME_GRACE_S if self.start_tick else None
        threading.Thread(target=self._watchdog, daemon=True).start()
        last_status = 0.0
        while True:
            self.live.apply(self.log)
            have_rec = not need_recorder or "recorder" in self.live.nodes
            now = time.monotonic()
            if have_rec and (len(self.live.robots) == self.n or (resumed_by is not None and now > resumed_by and self.live.robots)):
                return True
            if now > deadline:
                missing = sorted(set(range(self.n)) - self.live.robots)
                self.log.error("start timeout: robots missing %s%s", missing, "" if have_rec else ", no recorder")
                self.status("aborted", f"start timeout: robots missing {missing}" + ("" if have_rec else ", no recorder"))
                return False
            if now - last_status >= 0.5:
                self.status("waiting")
                last_status = now
            sample = self.cmd_sub.try_recv() or self.stop.recv(self.cmd_sub)
            if sample is not None and self.take(sample) is not None:
                self.drops.count("cmd_before_start")

    # -- the two clocks
    def _set_tick(self, k: int) -> None:
        self.tick, self.t_ns = k, tick_time_ns(k, self.dt)

    def run_lockstep(self) -> None:
        self._last_status = self._last_health = time.monotonic()
        self.running = True
        self.status("running")
        for k in range(self.start_tick, self.ticks):
            self._set_tick(k)
            self._apply_liveness()
            self.publish_tick()
            self._step(self._lockstep_commands(k), k)  # every command of the barrier is tick k's
            self._tick_done()

    def _lockstep_commands(self, k: int) -> dict[int, protocol.Command]:
        """The barrier: block until every robot's command of tick k is in (a death or robot_timeout releases it)."""
        waiting = self.members.waiting(k, self.live.robots, self.start_tick)
        cmds: dict[int, protocol.Command] = {}
        conflicts: set[int] = set()
        t_wait = time.monotonic()
        while waiting:
            waited = time.monotonic() - t_wait  # checked on every sample: a flood must not hold the barrier
            if waited > self.robot_timeout:
                self._time_out(waiting, k)
                break
            sample = self.cmd_sub.try_recv() or self.stop.recv(self.cmd_sub)
            msg = self.take(sample)
            if msg is None:
                _, died = self._apply_liveness()
                waiting -= died
                if waited > WATCHDOG_S:
                    self.drops.count("slow_tick", f"tick {k}: waiting for robots {sorted(waiting)}")
                continue
            if barrier_take(msg, k, self.live.robots, cmds, conflicts, self.last_cmds, self.drops):
                self._commanded(msg.id)
            if msg.id in cmds:
                waiting.discard(msg.id)
        for i in conflicts:  # two senders for one robot at this tick: neither steers it
            cmds.pop(i, None)
        self.last_cmds = cmds
        return cmds

    def _tick_done(self) -> None:
        """End of a tick in either mode: count it, publish status and health now and then, honour a stop."""
        self.counters["ticks"] += 1
        now = time.monotonic()
        if now - self._last_status >= STATUS_EVERY_S:
            self.status("running")
            self._last_status = now
        if now - self._last_health >= HEALTH_EVERY_S:
            self.health()
            self._last_health = now
        if self.stop.requested:
            raise Stopped(self.stop.signum)

    def _step(self, cmds: dict[int, protocol.Command], oldest: int) -> None:
        """Graph of tick k from the commands of tick >= ``oldest``, the rest braked; then limits and one RK4 step."""
        c = tick.world_commands(self.state, cmds, oldest, self.scn.limits, self.dt)
        self.graph_pub.put(protocol.encode(tick.graph_message(self.run, self.tick, self.t_ns, c.src, c.dst, c.braked)))
        if c.braked or self.braking.now or self.braking.logged:
            self.braking.update(c.braked, self.tick, self.counters, self.log, time.monotonic())
        self.state, self.applied = tick.step(self.state, c.u, c.tau, self.scn.limits, self.dt)

    def finish(self, state: str, reason: str = "") -> None:
        """Announce the end until the robots have gone (bounded), so that a late joiner hears it too;
        then close what the world declared that callbacks use (the scenario queryable last)."""
        if state == "done":
            self._set_tick(self.ticks)
        self.live.ended = True
        if state == "aborted":  # first: a robot believes an abort once no world token is left (agent.ending)
            self.token.undeclare()
        self.running = False  # the end's status lists the tokens still there: whom it waits for
        self._stop_watchdog.set()
        deadline = time.monotonic() + DONE_LINGER_S
        while True:
            self.status(state, reason)
            self.live.apply(self.log)
            if not self.live.robots or time.monotonic() > deadline:
                break
            time.sleep(0.1)  # re-announce period; the robots' liveliness DELETEs end it early
        self.health()
        self.waker.close()
        self.alive_sub.undeclare()
        self.spec_q.undeclare()

    def serve_run(self, need_recorder: bool, start_timeout_s: float) -> int:
        """Wait for the flock, run the clock of the scenario's mode, announce the end: exit status."""
        log = self.log
        log.info("run %s: %s, %d robots, %s, %d ticks of %g s", self.run, self.scn.name, self.n, self.scn.runtime.mode, self.ticks, self.dt)
        try:
            if not self.wait_for_start(need_recorder, start_timeout_s):
                self.finish("aborted", "start timeout")
                return 1
            log.info("start: %d robots alive", len(self.live.robots))
            t0 = time.perf_counter()
            (partial(realtime.run, self) if self.realtime else self.run_lockstep)()
            wall = time.perf_counter() - t0
            log.info("done: %d ticks in %.2f s wall (%.0f ticks/s); drops %s", self.ticks, wall, self.ticks / wall, self.drops.counters)
            self.finish("done")
            return 0
        except Stopped:
            log.warning("stopped by signal at tick %d", self.tick)
            self.finish("aborted", "stopped by signal")
            raise


def main(conf: zenoh.Config, args: argparse.Namespace, node: Node) -> int:
    scn = load_scenario(args.scenario)  # parsed once here; World serves it (spec.serve) to robots and recorder
    with open_session(conf) as session:
        world = World(session, scn, args.run, node, args.checkpoint, args.resume)
        return world.serve_run(not args.no_recorder, args.start_timeout)


def run(args: argparse.Namespace) -> int:
    if args.resume and args.checkpoint is None:
        raise CheckpointError("--resume needs --checkpoint PATH: the state to resume from")
    return runner.run(args, "world", main)
