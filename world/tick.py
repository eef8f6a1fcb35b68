"""One world tick, written once for ``zflock sim`` (``world.sim``) and the world process (``world.node``).

What the world does at tick k (ARCHITECTURE.md's information model) that both share:

- ``tick_time_ns(k, dt)``: the tick's simulated time, the one rounding every node uses;
- ``Obstacles.sense``: each robot's projection agents of X_k with the u applied over the last
  step, only those with ``distance < sensing_range``, sorted by (robot, obstacle);
- ``robot_messages``: per robot its ``ProjectionAgents`` (sensing robots only) and ``Odometry``;
  ``command_messages`` and ``graph_message`` for what the sim records in the robots' stead;
- ``world_commands``: the world's commands of tick k from the robots' latest, a braking command
  (``physics.braking_commands``) for every robot without a fresh one;
- ``step``: actuator limits and one RK4 step to X_{k+1};
- ``initial_graph``: G(0) by rule 1, which the goals' precondition checks and the realtime
  warm-up waits for.

The arithmetic is the laws' inputs exactly as the per-robot reference computes them: nothing here
may reorder a floating-point operation (lockstep runs equal the sim bit for bit).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from zflock import protocol
from zflock.agent import control
from zflock.config import Limits, Scenario
from zflock.layouts import State
from zflock.world.neighbours import pairs_within
from zflock.world.physics import Clipped, apply_limits, braking_commands, rk4_step


def tick_time_ns(k: int, dt: float) -> int:
    """Simulated time of tick k [ns]: ``round(k * dt * 1e9)``; the laws' time is this times 1e-9."""
    return round(k * dt * 1e9)


class Sensed(NamedTuple):
    """The projection agents of one tick, sorted by (owner, obstacle)."""

    owner: np.ndarray  # (B,) int64 robot
    obstacle: np.ndarray  # (B,) int64 obstacle index
    agents: control.ProjectionAgents  # (B,) arrays

    def bounds(self, n: int) -> list[int]:
        """Robot i's agents are ``[bounds[i], bounds[i + 1])``."""
        return np.searchsorted(self.owner, np.arange(n + 1)).tolist()


class Obstacles:
    """The scenario's circular obstacles as arrays, and what each robot senses of them."""

    def __init__(self, scn: Scenario) -> None:
        self.centre = np.array([[o.x, o.y] for o in scn.obstacles], dtype=float).reshape(-1, 2)
        self.radius = np.array([o.radius for o in scn.obstacles], dtype=float)
        self.sensing_range = scn.params.sensing_range

    def sense(self, state: State, u_applied: np.ndarray, q: np.ndarray | None = None) -> Sensed:
        """Agents of ``state`` (positions ``q`` = ``state.q`` if not given) under ``u_applied`` (N,)."""
        k = self.radius.size
        if k == 0:
            return Sensed(np.zeros(0, np.int64), np.zeros(0, np.int64), control.empty_agents())
        q = state.q if q is None else q
        n = state.x.size
        owner = np.repeat(np.arange(n, dtype=np.int64), k)
        obs = np.tile(np.arange(k, dtype=np.int64), n)
        beta = control.project_on_circle(
            q[owner], state.theta[owner], state.v[owner], state.w[owner], u_applied[owner],
            self.centre[obs], self.radius[obs],
        )
        sensed = beta.distance < self.sensing_range
        return Sensed(owner[sensed], obs[sensed], control.ProjectionAgents(*(f[sensed] for f in beta)))


def agents_to_messages(beta: control.ProjectionAgents, obstacle_ids: np.ndarray) -> list[protocol.ProjectionAgent]:
    """control.ProjectionAgents arrays (B,) -> ProjectionAgent messages, in the order given."""
    return [
        protocol.ProjectionAgent(
            obstacle=int(obstacle_ids[b]),
            x=float(beta.q[b, 0]),
            y=float(beta.q[b, 1]),
            vx=float(beta.velocity[b, 0]),
            vy=float(beta.velocity[b, 1]),
            v=float(beta.v[b]),
            theta=float(beta.theta[b]),
            theta_dot=float(beta.theta_dot[b]),
            theta_ddot=float(beta.theta_ddot[b]),
            distance=float(beta.distance[b]),
        )
        for b in range(beta.v.shape[0])
    ]


def nothing_applied(n: int) -> Clipped:
    """The commands applied before the first tick: u = tau = 0, nothing clipped."""
    no = np.zeros(n, dtype=bool)
    return Clipped(np.zeros(n), np.zeros(n), no, no)


class WorldCommands(NamedTuple):
    """What the world applies at one tick, before the limits."""

    u: np.ndarray  # (N,)
    tau: np.ndarray  # (N,)
    src: list[int]  # directed edges of the fresh commands, by (owner id, its neighbour list)
    dst: list[int]
    braked: list[int]  # ascending: robots without a fresh command, braked


def world_commands(
    state: State, cmds: dict[int, protocol.Command], oldest: int, limits: Limits, dt: float
) -> WorldCommands:
    """Tick k's commands: robot i's ``cmds[i]`` if its tick is >= ``oldest``, else (stale, or none:
    dead, timed out, not yet commanding, two senders) the brake, which drives its v and w to zero
    so that its body comes to rest instead of coasting on whatever it last did.

    Lockstep passes ``oldest = k`` (every command of the barrier is tick k's), realtime
    ``k - window`` (the ``CommandGate``'s window: stale exactly when no longer admissible).
    A robot that commands on time gets its own u and tau unchanged (lockstep equals the sim).
    """
    n = state.x.size
    u = np.zeros(n)
    tau = np.zeros(n)
    fresh = np.zeros(n, dtype=bool)
    src: list[int] = []
    dst: list[int] = []
    for i in sorted(cmds):  # the loop the world always had; the brake itself is vectorised
        c = cmds[i]
        if c.tick < oldest:
            continue
        u[i], tau[i] = c.u, c.tau
        fresh[i] = True
        src.extend([i] * len(c.neighbours))
        dst.extend(c.neighbours)
    braked = np.flatnonzero(~fresh)
    if braked.size:
        u[braked], tau[braked] = braking_commands(state.v[braked], state.w[braked], dt, limits.u_max, limits.tau_max)
    return WorldCommands(u, tau, src, dst, braked.tolist())


def step(state: State, u: np.ndarray, tau: np.ndarray, limits: Limits, dt: float) -> tuple[State, Clipped]:
    """X_{k+1} from X_k under the computed commands (N,), and what was applied (after the limits)."""
    c = apply_limits(u, tau, limits.u_max, limits.tau_max)
    return rk4_step(state, c.u, c.tau, dt), c


def robot_messages(
    run: str, k: int, t_ns: int, state: State, applied: Clipped, sensed: Sensed
) -> tuple[dict[int, protocol.ProjectionAgents], list[protocol.Odometry]]:
    """Tick k's messages to the robots: beta of each sensing robot (ascending ids), odometry of every robot.

    Robot i must be sent its beta (if any) before its odometry, which counts them (``beta_count``).
    """
    n = state.x.size
    bounds = sensed.bounds(n)
    betas: dict[int, protocol.ProjectionAgents] = {}
    if sensed.owner.size:
        msgs = agents_to_messages(sensed.agents, sensed.obstacle)
        for i in np.unique(sensed.owner).tolist():
            agents = msgs[bounds[i] : bounds[i + 1]]
            betas[i] = protocol.ProjectionAgents(run=run, tick=k, t_ns=t_ns, id=i, agents=agents)
    x, y, th, v, w = (a.tolist() for a in state)
    ua, ta, cu, ct = (a.tolist() for a in applied)
    odoms = [
        protocol.Odometry(
            run=run, tick=k, t_ns=t_ns, id=i, x=x[i], y=y[i], theta=th[i], v=v[i], w=w[i],
            u=ua[i], tau=ta[i], u_clipped=cu[i], tau_clipped=ct[i], beta_count=bounds[i + 1] - bounds[i],
        )
        for i in range(n)
    ]
    return betas, odoms


def command_messages(
    run: str, k: int, t_ns: int, cmd: control.Commands, src: np.ndarray, dst: np.ndarray, sensed: Sensed
) -> list[protocol.Command]:
    """The N lockstep commands of tick k as the robots send them: edges src -> dst sorted by (src, dst)."""
    n = cmd.u.size
    b_bounds = sensed.bounds(n)
    e_bounds = np.searchsorted(src, np.arange(n + 1)).tolist()
    dst_l, obs_l = dst.tolist(), sensed.obstacle.tolist()
    u, tau, ref = cmd.u.tolist(), cmd.tau.tolist(), cmd.theta_ref.tolist()
    out = []
    for i in range(n):
        nbs = dst_l[e_bounds[i] : e_bounds[i + 1]]
        out.append(
            protocol.Command(
                run=run, tick=k, t_ns=t_ns, id=i, u=u[i], tau=tau[i], neighbours=nbs,
                neighbour_ticks=[max(k - 1, 0)] * len(nbs), obstacles=obs_l[b_bounds[i] : b_bounds[i + 1]],
                theta_ref=ref[i], seq=k,
            )
        )
    return out


def graph_message(
    run: str, k: int, t_ns: int, src: np.ndarray | list[int], dst: np.ndarray | list[int], braked: list[int] | None = None
) -> protocol.Graph:
    """Tick k's directed edges src -> dst (dst in N_src) of the commands applied, and the robots braked."""
    if isinstance(src, np.ndarray):
        src, dst = src.tolist(), dst.tolist()
    return protocol.Graph(run=run, tick=k, t_ns=t_ns, src=src, dst=dst, braked=braked or [])


class TickRecord(NamedTuple):
    """Everything one tick of the sim writes to a recording."""

    k: int
    t_ns: int
    state: State  # X_k
    applied: Clipped  # over the step that led to X_k
    sensed: Sensed  # the agents of X_k
    cmd: control.Commands  # computed (before the limits)
    src: np.ndarray  # directed edges src -> dst, sorted by (src, dst)
    dst: np.ndarray


def initial_graph(scn: Scenario, state0: State) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """G(0) by rule 1 (eps1 < r < R - eps2): undirected pairs i < j and their distances."""
    p = scn.params
    i, j, r = pairs_within(state0.q, p.R)
    keep = (r > p.eps1) & (r < p.R - p.eps2)
    return i[keep], j[keep], r[keep]


def initial_neighbours(scn: Scenario, state0: State) -> list[set[int]]:
    """Per robot, its neighbours in G(0) (rule 1): whom it should hear before the realtime clock starts."""
    i, j, _ = initial_graph(scn, state0)
    want: list[set[int]] = [set() for _ in range(state0.x.size)]
    for a, b in zip(i.tolist(), j.tolist()):
        want[a].add(b)
        want[b].add(a)
    return want
