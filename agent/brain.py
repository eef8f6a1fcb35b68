"""One robot's controller between its messages and the pure laws of ``control``.

Holds the only state a robot keeps from tick to tick: which neighbours are edges (the
hysteresis graph is robot-local) and whether its graph has started (rule 1 applies on the
first tick it has any neighbour in range). No I/O and no clock: the node feeds it decoded
messages and publishes what it returns, and the vectorised simulator reproduces it exactly.
Which states a decision uses is ARCHITECTURE.md's information model (step 3).
"""

from __future__ import annotations

import itertools
import operator
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from zflock import protocol
from zflock.agent import control, robust
from zflock.config import Scenario

_by_id = operator.attrgetter("id")
_by_obstacle = operator.attrgetter("obstacle")
_NO_NEIGHBOURS = np.zeros((0, 4))
_NO_NEIGHBOURS.setflags(write=False)
# Beyond this squared distance a neighbour is certainly no edge: np.hypot is within an ulp of the true
# distance, dx^2 + dy^2 within a few, and this is R^2 (1 + 1e-6)^2.
_REACH = 1.0 + 1e-6
BRAKE_S = 0.5  # time constant of the robot's own braking command [simulated s]


def braking(v: float, w: float, scn: Scenario) -> tuple[float, float]:
    """The robot's command while its world is lost: u = -v / BRAKE_S, tau = -w / BRAKE_S, each
    clipped to the actuator limits and the arena's cmd_max. Applied, it takes v and w to zero
    exponentially (time constant BRAKE_S, never past zero); not the paper's law, a safe stop."""
    lim, cap = scn.limits, scn.arena.cmd_max
    u = max(-min(lim.u_max, cap), min(min(lim.u_max, cap), -v / BRAKE_S))
    tau = max(-min(lim.tau_max, cap), min(min(lim.tau_max, cap), -w / BRAKE_S))
    return u, tau


class Decision(NamedTuple):
    u: float
    tau: float
    neighbours: list[int]  # N_i used, ascending ids
    neighbour_ticks: list[int]
    obstacles: list[int]  # obstacles whose agents were used
    theta_ref: float
    clamped: bool = False  # robust controller: its clamp cut u or tau (agent/robust.py, mechanism 4)


def agents_to_arrays(agents: Sequence[protocol.ProjectionAgent]) -> control.ProjectionAgents:
    """ProjectionAgent messages -> control.ProjectionAgents arrays (B,), in the order given."""
    if not agents:
        return control.empty_agents()
    a = np.array(
        [[g.x, g.y, g.vx, g.vy, g.v, g.theta, g.theta_dot, g.theta_ddot, g.distance] for g in agents], dtype=float
    )
    return control.ProjectionAgents(a[:, 0:2], a[:, 2:4], a[:, 4], a[:, 5], a[:, 6], a[:, 7], a[:, 8])


class Brain:
    """The controller of robot ``robot_id`` in scenario ``scn``."""

    def __init__(self, robot_id: int, scn: Scenario) -> None:
        self.id = robot_id
        self.params = scn.params
        self.is_leader = np.array([scn.leader is not None and scn.leader.id == robot_id])
        self.v_r = scn.leader.v_r if scn.leader is not None else 0.0
        self.edges: set[int] = set()
        self.started = False
        self.reach2 = (scn.params.R * _REACH) ** 2
        # "plain": the paper's law as is, one state per neighbour taken as q_j(t) now. "robust"
        # ([controller] kind, agent/robust.py has the long form and the measurements), around the same laws:
        # 1. memory with a TTL: on a lossy radio a neighbour lost for one tick keeps entering the laws
        #    (plain drops it from that command), an older late state never replaces a newer one;
        # 2. extrapolation to odom.t_ns (unicycle arc): a late state is used where the neighbour is now;
        # 3. so the edge rule sees a silent neighbour at its extrapolated distance with `was` kept: an
        #    edge at R - eps2 <= r < R survives a missing tick (plain loses it for good, rule 3);
        # 4. a clamp to the theorem's bounds: whatever arrives, a command stays within them.
        ctl = scn.controller
        self.memory = robust.RobustMemory.for_scenario(scn, ctl.ttl) if ctl.kind == "robust" else None

    def reset(self) -> None:
        """Forget the graph (a restarted robot starts its graph afresh)."""
        self.edges.clear()
        self.started = False
        if self.memory is not None:
            self.memory.clear()

    def decide(
        self,
        odom: protocol.Odometry,
        neighbours: Sequence[protocol.RobotState],
        agents: Sequence[protocol.ProjectionAgent],
    ) -> Decision:
        """Commands for ``odom`` from one state per neighbour (any order) and the sensed agents.

        Robust: the states taken in join the neighbour memory, and the remembered ones within its
        TTL, extrapolated to ``odom.t_ns``, are the neighbours (mechanisms 1-3); the commands are
        clamped to the theorem's bounds (mechanism 4).
        """
        p = self.params
        if self.memory is not None:
            self.memory.update(neighbours, odom.t_ns)
            neighbours = self.memory.neighbours_at(odom.t_ns)
        used, kept, r = self._edges(odom, neighbours)  # N_i, its (E, 4) rows dx, dy, theta, v and (E,) r
        if agents:
            agents = sorted(agents, key=_by_obstacle)
        beta = agents_to_arrays(agents)
        t = odom.t_ns * 1e-9
        # theta, v, w (1,) and q (1, 2) as views of one array; contiguous ones, as the simulator's are
        # (numpy's sin and cos must take the same loop for the same numbers)
        own = np.array([odom.theta, odom.v, odom.w, odom.x, odom.y])
        cmd = control.commands(
            theta=own[0:1], v=own[1:2], w=own[2:3], q=own[None, 3:5],
            owner=np.zeros(len(used), dtype=np.int64),
            q_nb=None,  # nb_offset: the offsets and distances the edge rule used
            theta_nb=kept[:, 2], v_nb=kept[:, 3],
            beta_owner=np.zeros(len(agents), dtype=np.int64), beta=beta,
            theta_r=p.theta_r + p.theta_r_rate * t, theta_r_rate=p.theta_r_rate,
            is_leader=self.is_leader, v_r=self.v_r, p=p,
            nb_offset=(kept[:, 0], kept[:, 1], r),
        )
        u, tau, clamped = float(cmd.u[0]), float(cmd.tau[0]), False
        if self.memory is not None:
            u, tau, clamped = self.memory.clamp(u, tau, robust.feedforward(agents))
        return Decision(u, tau, [s.id for s in used], [s.tick for s in used], [g.obstacle for g in agents], float(cmd.theta_ref[0]), clamped)

    def _edges(self, odom: protocol.Odometry, neighbours: Sequence[protocol.RobotState]) -> tuple[list[protocol.RobotState], np.ndarray, np.ndarray]:
        """The hysteresis graph's step: the neighbours that are edges now (ascending ids), their rows
        (q_i - q_j as numpy's q - q_j gives it, theta_j, v_j) and distances; updates edges and started."""
        p = self.params
        ox, oy, me, reach2 = odom.x, odom.y, self.id, self.reach2
        # A state farther than R (by far more than rounding: reach2) is no edge under any rule and
        # starts no graph, so only the others go to the edge rule: the same edges, fewer numbers.
        near = [s for s in neighbours if s.id != me and (dx := ox - s.x) * dx + (dy := oy - s.y) * dy < reach2]
        near.sort(key=_by_id)
        if not near:
            self.edges = set()
            return [], _NO_NEIGHBOURS, _NO_NEIGHBOURS[:, 0]
        nb = np.array([(ox - s.x, oy - s.y, s.theta, s.v) for s in near])  # (E0, 4); its columns are views
        r = np.hypot(nb[:, 0], nb[:, 1])  # (E0,)
        edges = self.edges
        was = np.array([s.id in edges for s in near], dtype=bool)
        present = control.hysteresis_edges(was, r, np.True_ if not self.started else np.False_, p)
        if not self.started and (r < p.R).any():
            self.started = True
        used = list(itertools.compress(near, present.tolist()))
        self.edges = {s.id for s in used}
        return used, nb[present], r[present]
