"""``zflock world SCENARIO --run RUN``: the world process — true state, clock, physics, obstacle agents.

Per tick k it sends robot i its projection agents (``beta``, only when it senses an obstacle)
and then its ``odom`` (true state X_k[i] and the commands applied over the last step), takes
each live robot's ``cmd``, publishes the ``graph`` of the commands' neighbour lists, clips with
``physics.apply_limits`` and integrates ``physics.rk4_step``. ``status`` goes waiting ->
running -> done (or aborted) and is re-published whenever the set of live robots changes.

Robots are alive while their liveliness token (``keys.alive_robot``) is; a robot that dies
(process killed: the token's DELETE arrives within milliseconds) is dropped from the wait and
its command held at zero; its body keeps moving and its odometry keeps being published, so a
restarted process picks up where its body is.

Lockstep: tick 0 starts once every robot (and the recorder, unless ``--no-recorder``) is alive;
then tick k+1 starts only when every live robot's command for tick k is in. The wait is a
blocking ``recv`` on the command channel: a liveliness change (or a one-second watchdog) wakes
it with an empty local sample on the ``robot/wake/cmd`` key, so no polling burns the CPU the
robots need. Realtime: after a warm-up at X_0 (the clock is held until every robot commands with the
neighbours it should have heard, at most WARM_UP_S), steps of 1/world_hz simulated seconds at
world_hz x time_scale per wall second with the latest command of each robot; nothing waits.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from zflock.agent import control
from zflock.agent.brain import agents_to_messages
from zflock.layouts import initial_state
from zflock.world.neighbours import pairs_within
from zflock.layouts import State
from zflock.world.physics import apply_limits, rk4_step

from zflock import keys, protocol
from zflock.config import Scenario, load_scenario
from zflock.errors import ProtocolError
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session, zenoh_config
from zflock.nodes.runner import Drops, Stopped, StopSignals, Waker, run_id, setup_logging, tick_congestion

WAKE = "wake"  # robot id chunk of the world's local wake-up key (never a number, so never a robot)
STATUS_EVERY_S = 0.1  # progress status while running [wall s]
HEALTH_EVERY_S = 1.0
WARM_UP_S = 5.0  # realtime: longest hold of the clock at t = 0 for the robots to hear each other
WATCHDOG_S = 1.0  # a waiting world wakes this often to log who it waits for
DONE_LINGER_S = 5.0  # after done: re-announce until robots and recorder have left, at most this long


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="built-in scenario name or TOML path")
    p.add_argument("--run", required=True, type=run_id, help="run id (one key chunk: A-Z a-z 0-9 _ . -)")
    p.add_argument("--no-recorder", action="store_true", help="start without waiting for a recorder")
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S", help="abort if the robots are not all alive after S wall seconds (default 120)")
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


@dataclass
class Liveness:
    """Who is alive, fed by the liveliness callback through a queue (the main loop applies it)."""

    n: int
    robots: set[int] = field(default_factory=set)
    nodes: set[str] = field(default_factory=set)
    events: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)

    def apply(self, log: logging.Logger) -> tuple[set[int], set[int]]:
        """Apply queued events; returns (robots that appeared, robots that died)."""
        born: set[int] = set()
        died: set[int] = set()
        while True:
            try:
                kind, key = self.events.get_nowait()
            except queue.Empty:
                return born, died
            parts = key.split("/")
            if len(parts) == 5 and parts[3] == "robot":
                try:
                    rid = int(parts[4])
                except ValueError:
                    continue
                if not 0 <= rid < self.n:
                    continue
                if kind == zenoh.SampleKind.PUT and rid not in self.robots:
                    self.robots.add(rid)
                    born.add(rid)
                    died.discard(rid)
                    log.info("robot %d alive", rid)
                elif kind == zenoh.SampleKind.DELETE and rid in self.robots:
                    self.robots.discard(rid)
                    died.add(rid)
                    born.discard(rid)
                    log.warning("robot %d died (liveliness token gone)", rid)
            elif len(parts) == 4:
                (self.nodes.add if kind == zenoh.SampleKind.PUT else self.nodes.discard)(parts[3])


class World:
    def __init__(self, session: zenoh.Session, scn: Scenario, run: str, drops: Drops, log: logging.Logger) -> None:
        self.s = session
        self.scn = scn
        self.run = run
        self.n = scn.robots
        self.drops = drops
        self.log = log
        self.dec = protocol.decoder()
        self.realtime = scn.runtime.mode == "realtime"
        # Realtime integrates at world_hz; lockstep at the scenario's dt.
        self.dt = 1.0 / scn.runtime.world_hz if self.realtime else scn.timing.dt
        self.ticks = round(scn.timing.duration / self.dt)
        self.live = Liveness(self.n)
        self.tick = 0
        self.t_ns = 0
        cc = tick_congestion(scn.runtime.mode)
        self.odom_pub = [session.declare_publisher(keys.odom(run, i), congestion_control=cc) for i in range(self.n)]
        self.beta_pub = [session.declare_publisher(keys.beta(run, i), congestion_control=cc) for i in range(self.n)]
        self.graph_pub = session.declare_publisher(keys.graph(run), congestion_control=cc)
        # Status too: it is re-published every STATUS_EVERY_S and the end until the robots leave, and in
        # realtime one BLOCK message to a starved robot stalls the router's reading of our link.
        self.status_pub = session.declare_publisher(keys.status(run), congestion_control=cc)
        self.health_pub = session.declare_publisher(keys.health(run, "world"))
        self.waker = Waker(session, keys.cmd(run, WAKE))
        self.cmd_sub = session.declare_subscriber(keys.cmd(run, "*"), zenoh.handlers.FifoChannel(65536))
        self.alive_sub = session.liveliness().declare_subscriber(
            f"{keys.run_prefix(run)}/alive/**", drops.guard(self._on_alive, "alive"), history=True
        )
        self.token = session.liveliness().declare_token(keys.alive_node(run, "world"))
        self.obs_c = np.array([[o.x, o.y] for o in scn.obstacles], dtype=float).reshape(-1, 2)
        self.obs_r = np.array([o.radius for o in scn.obstacles], dtype=float)
        self.counters: dict[str, int] = {"ticks": 0, "cmds": 0, "deaths": 0, "births": 0}
        self._stop_watchdog = threading.Event()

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
            alive=sorted(self.live.robots), wall_ns=time.time_ns(), reason=reason,
        )
        self.status_pub.put(protocol.encode(msg))

    def health(self) -> None:
        msg = protocol.Health(
            run=self.run, tick=self.tick, t_ns=self.t_ns, node="world", counters={**self.counters, **self.drops.counters}
        )
        self.health_pub.put(protocol.encode(msg))

    def _agents(self, st: State, u_app: np.ndarray) -> list[list[protocol.ProjectionAgent]]:
        """Each robot's sensed projection agents, sorted by obstacle (empty lists without obstacles)."""
        n, m = self.n, self.obs_r.size
        if m == 0:
            return [[] for _ in range(n)]
        owner = np.repeat(np.arange(n), m)
        obs = np.tile(np.arange(m), n)
        beta = control.project_on_circle(
            st.q[owner], st.theta[owner], st.v[owner], st.w[owner], u_app[owner], self.obs_c[obs], self.obs_r[obs]
        )
        sensed = beta.distance < self.scn.params.sensing_range
        out: list[list[protocol.ProjectionAgent]] = [[] for _ in range(n)]
        if sensed.any():
            msgs = agents_to_messages(control.ProjectionAgents(*(f[sensed] for f in beta)), obs[sensed])
            for i, a in zip(owner[sensed].tolist(), msgs):
                out[i].append(a)
        return out

    def publish_tick(self, st: State, u_app: np.ndarray, tau_app: np.ndarray, clip_u: np.ndarray, clip_tau: np.ndarray) -> None:
        """beta (sensing robots) then odom, for every robot, live or not (a dead robot's body still moves)."""
        run, k, t_ns = self.run, self.tick, self.t_ns
        agents = self._agents(st, u_app)
        x, y, th, v, w = (a.tolist() for a in st)
        ua, ta, cu, ct = u_app.tolist(), tau_app.tolist(), clip_u.tolist(), clip_tau.tolist()
        enc = protocol.encode
        for i in range(self.n):
            if agents[i]:
                self.beta_pub[i].put(enc(protocol.ProjectionAgents(run=run, tick=k, t_ns=t_ns, id=i, agents=agents[i])))
            self.odom_pub[i].put(
                enc(
                    protocol.Odometry(
                        run=run, tick=k, t_ns=t_ns, id=i, x=x[i], y=y[i], theta=th[i], v=v[i], w=w[i],
                        u=ua[i], tau=ta[i], u_clipped=cu[i], tau_clipped=ct[i], beta_count=len(agents[i]),
                    )
                )
            )

    # -- commands
    def take(self, sample: zenoh.Sample) -> protocol.Command | None:
        """A valid command from a sample, or None (a wake-up, or a counted drop)."""
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if not payload and key == self.waker.key:
            return None
        try:
            msg = protocol.decode(self.dec, payload, run=self.run, robots=self.n)
        except ProtocolError as exc:
            self.drops.count("cmd_invalid", f"{key}: {exc}")
            return None
        if not isinstance(msg, protocol.Command):
            self.drops.count("cmd_wrong_type", f"{key}: {type(msg).__name__}")
            return None
        try:
            key_id = keys.robot_id_from_key(key)
        except ValueError:
            key_id = -1
        if key_id != msg.id:
            self.drops.count("cmd_id_mismatch", f"{key} carries id {msg.id}")
            return None
        self.counters["cmds"] += 1
        return msg

    def _apply_liveness(self) -> tuple[set[int], set[int]]:
        born, died = self.live.apply(self.log)
        self.counters["births"] += len(born)
        self.counters["deaths"] += len(died)
        if born or died:
            self.status("running")  # at once, so that who watches the run sees a death within milliseconds
        return born, died

    # -- start
    def wait_for_start(self, stop: StopSignals, need_recorder: bool, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        threading.Thread(target=self._watchdog, daemon=True).start()
        last_status = 0.0
        while True:
            self.live.apply(self.log)
            have_rec = not need_recorder or "recorder" in self.live.nodes
            if len(self.live.robots) == self.n and have_rec:
                return True
            now = time.monotonic()
            if now > deadline:
                missing = sorted(set(range(self.n)) - self.live.robots)
                self.log.error("start timeout: robots missing %s%s", missing, "" if have_rec else ", no recorder")
                self.status("aborted", f"start timeout: robots missing {missing}" + ("" if have_rec else ", no recorder"))
                return False
            if now - last_status >= 0.5:
                self.status("waiting")
                last_status = now
            sample = self.cmd_sub.try_recv() or stop.recv(self.cmd_sub)
            if sample is not None and self.take(sample) is not None:
                self.drops.count("cmd_before_start")

    # -- the two clocks
    def _start_state(self) -> tuple[State, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """X_0 and, for its odometry, no command applied yet: u, tau zero and nothing clipped."""
        n = self.n
        no = np.zeros(n, dtype=bool)
        return initial_state(self.scn), np.zeros(n), np.zeros(n), no, no

    def run_lockstep(self, stop: StopSignals) -> None:
        st, u_app, tau_app, clip_u, clip_tau = self._start_state()
        self._last_status = self._last_health = time.monotonic()
        self.status("running")
        for k in range(self.ticks):
            self.tick, self.t_ns = k, round(k * self.dt * 1e9)
            self._apply_liveness()
            waiting = set(self.live.robots)
            self.publish_tick(st, u_app, tau_app, clip_u, clip_tau)
            cmds: dict[int, protocol.Command] = {}
            t_wait = time.monotonic()
            while waiting:
                sample = self.cmd_sub.try_recv() or stop.recv(self.cmd_sub)
                msg = self.take(sample)
                if msg is None:
                    _, died = self._apply_liveness()
                    waiting -= died
                    if time.monotonic() - t_wait > WATCHDOG_S:
                        self.drops.count("slow_tick", f"tick {k}: waiting for robots {sorted(waiting)}")
                    continue
                if msg.tick != k:
                    self.drops.count("cmd_stale", f"robot {msg.id} tick {msg.tick} at tick {k}")
                    continue
                if msg.id in cmds:
                    self.drops.count("cmd_duplicate", f"robot {msg.id} tick {k}")
                    continue
                if msg.id not in self.live.robots:
                    self.drops.count("cmd_not_alive", f"robot {msg.id}")
                    continue
                cmds[msg.id] = msg
                waiting.discard(msg.id)
            st, u_app, tau_app, clip_u, clip_tau = self._step(st, cmds)
            self._tick_done(stop)

    def _tick_done(self, stop: StopSignals) -> None:
        """End of a tick in either mode: count it, publish status and health now and then, honour a stop."""
        self.counters["ticks"] += 1
        now = time.monotonic()
        if now - self._last_status >= STATUS_EVERY_S:
            self.status("running")
            self._last_status = now
        if now - self._last_health >= HEALTH_EVERY_S:
            self.health()
            self._last_health = now
        if stop.requested:
            raise Stopped(stop.signum)

    def run_realtime(self, stop: StopSignals) -> None:
        st, u_app, tau_app, clip_u, clip_tau = self._start_state()
        period = self.dt / self.scn.runtime.time_scale  # wall seconds per step
        latest: dict[int, protocol.Command] = {}
        self.status("running")
        self._warm_up(st, period, latest)
        t0 = self._last_status = self._last_health = time.monotonic()
        for k in range(self.ticks):
            self.tick, self.t_ns = k, round(k * self.dt * 1e9)
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                self.counters["late_steps"] = self.counters.get("late_steps", 0) + 1
            _, died = self._apply_liveness()
            for i in died:
                latest.pop(i, None)
            self.publish_tick(st, u_app, tau_app, clip_u, clip_tau)
            self._latest_commands(latest)
            st, u_app, tau_app, clip_u, clip_tau = self._step(st, latest)
            self._tick_done(stop)

    def _latest_commands(self, latest: dict[int, protocol.Command]) -> None:
        while (sample := self.cmd_sub.try_recv()) is not None:
            msg = self.take(sample)
            if msg is None or msg.id not in self.live.robots:
                continue
            old = latest.get(msg.id)
            if old is not None and (msg.tick, msg.seq) < (old.tick, old.seq):
                self.drops.count("cmd_out_of_order", f"robot {msg.id}")
                continue
            latest[msg.id] = msg

    def _warm_up(self, st: State, period: float, latest: dict[int, protocol.Command]) -> None:
        """Realtime: hold the clock at X_0 until every live robot commands with the neighbours it
        should have heard (rule 1 of the graph at X_0), so that t = 0 means what it means in lockstep;
        at most WARM_UP_S."""
        p = self.scn.params
        i, j, r = pairs_within(st.q, p.R)
        keep = (r > p.eps1) & (r < p.R - p.eps2)
        want: dict[int, set[int]] = {k: set() for k in range(self.n)}
        for a, b in zip(i[keep].tolist(), j[keep].tolist()):
            want[a].add(b)
            want[b].add(a)
        zeros = np.zeros(self.n)
        no = np.zeros(self.n, dtype=bool)
        deadline = time.monotonic() + WARM_UP_S
        while time.monotonic() < deadline:
            self._apply_liveness()
            self.publish_tick(st, zeros, zeros, no, no)
            time.sleep(period)  # robots step on X_0 at their own rate meanwhile
            self._latest_commands(latest)
            if all(k in latest and want[k] <= set(latest[k].neighbours) for k in self.live.robots):
                return
        late = sorted(k for k in self.live.robots if k not in latest or not want[k] <= set(latest[k].neighbours))
        self.drops.count("warm_up_timeout", f"robots {late} had not heard all their neighbours")

    def _step(self, st: State, cmds: dict[int, protocol.Command]):
        """Graph of tick k from the commands, then limits and one RK4 step; absent robots get 0."""
        n = self.n
        u = np.zeros(n)
        tau = np.zeros(n)
        src: list[int] = []
        dst: list[int] = []
        for i in sorted(cmds):
            c = cmds[i]
            u[i], tau[i] = c.u, c.tau
            src.extend([i] * len(c.neighbours))
            dst.extend(c.neighbours)
        self.graph_pub.put(protocol.encode(protocol.Graph(run=self.run, tick=self.tick, t_ns=self.t_ns, src=src, dst=dst)))
        c = apply_limits(u, tau, self.scn.limits.u_max, self.scn.limits.tau_max)
        return rk4_step(st, c.u, c.tau, self.dt), c.u, c.tau, c.u_clipped, c.tau_clipped

    def finish(self, state: str, reason: str = "") -> None:
        """Announce the end until the robots have gone (bounded), so that a late joiner hears it too."""
        if state == "done":
            self.tick, self.t_ns = self.ticks, round(self.ticks * self.dt * 1e9)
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


def main(conf: zenoh.Config, args: argparse.Namespace, stop: StopSignals) -> int:
    log = setup_logging("world")
    scn = load_scenario(args.scenario)
    run = args.run
    drops = Drops(log)
    with open_session(conf) as session:
        world = World(session, scn, run, drops, log)
        log.info("run %s: %s, %d robots, %s, %d ticks of %g s", run, scn.name, world.n, scn.runtime.mode, world.ticks, world.dt)
        try:
            if not world.wait_for_start(stop, not args.no_recorder, args.start_timeout):
                world.finish("aborted", "start timeout")
                return 1
            log.info("start: %d robots alive", len(world.live.robots))
            t0 = time.perf_counter()
            (world.run_realtime if world.realtime else world.run_lockstep)(stop)
            wall = time.perf_counter() - t0
            log.info("done: %d ticks in %.2f s wall (%.0f ticks/s); drops %s", world.ticks, wall, world.ticks / wall, drops.counters)
            world.finish("done")
            return 0
        except Stopped:
            log.warning("stopped by signal at tick %d", world.tick)
            world.finish("aborted", "stopped by signal")
            return 130


def run(args: argparse.Namespace) -> int:
    stop = StopSignals()
    return main(zenoh_config(args), args, stop)
