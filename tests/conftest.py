"""Shared fixtures: a slow per-robot reference of the lockstep information model; the hypothesis
profile of mutation runs. (Shared helpers that are not fixtures: ``tests/helpers``.)"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, settings

from zflock import protocol
from zflock.agent import control
from zflock.agent.brain import Brain
from zflock.config import Scenario
from zflock.layouts import initial_state
from zflock.world.physics import apply_limits, rk4_step
from zflock.world.tick import agents_to_messages

if os.environ.get("ZFLOCK_MUTATION"):  # tests/mutation.sh: a failing example is enough, no shrinking; the same examples every run
    settings.register_profile(
        "mutation", phases=[Phase.explicit, Phase.reuse, Phase.generate], derandomize=True, database=None, deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    settings.load_profile("mutation")


class Reference(NamedTuple):
    states: np.ndarray  # (K, N, 5) x, y, theta, v, w at ticks 0..K-1
    u: np.ndarray  # (K, N) computed (before limits)
    tau: np.ndarray  # (K, N)
    neighbours: list[list[list[int]]]  # [tick][robot] -> N_i ascending
    obstacles: list[list[list[int]]]  # [tick][robot] -> sensed obstacle ids


def run_brains(scn: Scenario, ticks: int) -> Reference:
    """One ``Brain`` per robot fed through real protocol messages, world loop in plain Python.

    Exactly ARCHITECTURE.md's information model: tick k uses the robot's own X_k, the agents of
    X_k with the u applied over the last step, and every other robot's X_{k-1} state message.
    """
    p = scn.params
    n = scn.robots
    st = initial_state(scn)
    brains = [Brain(i, scn) for i in range(n)]
    centre = np.array([[o.x, o.y] for o in scn.obstacles], dtype=float).reshape(-1, 2)
    radius = np.array([o.radius for o in scn.obstacles], dtype=float)
    prev = None
    u_app = np.zeros(n)
    states, us, taus, nbs_all, obs_all = [], [], [], [], []
    for k in range(ticks):
        t_ns = round(k * scn.timing.dt * 1e9)
        src = prev if prev is not None else st  # tick 0: the tick-0 states, exchanged before the first command
        msgs_prev = [
            protocol.RobotState(run="r", tick=max(k - 1, 0), t_ns=0, id=j, x=src.x[j], y=src.y[j], theta=src.theta[j], v=src.v[j], w=src.w[j])
            for j in range(n)
        ]
        u = np.zeros(n)
        tau = np.zeros(n)
        nbs, obs = [], []
        for i in range(n):
            od = protocol.Odometry(run="r", tick=k, t_ns=t_ns, id=i, x=st.x[i], y=st.y[i], theta=st.theta[i], v=st.v[i], w=st.w[i])
            agents = []
            if radius.size:
                m = radius.size
                b = control.project_on_circle(
                    np.repeat([[st.x[i], st.y[i]]], m, 0), np.full(m, st.theta[i]), np.full(m, st.v[i]),
                    np.full(m, st.w[i]), np.full(m, u_app[i]), centre, radius,
                )
                agents = [a for a, s in zip(agents_to_messages(b, np.arange(m)), b.distance < p.sensing_range) if s]
            d = brains[i].decide(od, [s for s in msgs_prev if s.id != i], agents)
            u[i], tau[i] = d.u, d.tau
            nbs.append(d.neighbours)
            obs.append(d.obstacles)
        states.append(np.stack(st, axis=1))
        us.append(u)
        taus.append(tau)
        nbs_all.append(nbs)
        obs_all.append(obs)
        c = apply_limits(u, tau, scn.limits.u_max, scn.limits.tau_max)
        prev, u_app = st, c.u
        st = rk4_step(st, c.u, c.tau, scn.timing.dt)
    return Reference(np.array(states), np.array(us), np.array(taus), nbs_all, obs_all)


@pytest.fixture
def brain_reference() -> Callable[[Scenario, int], Reference]:
    return run_brains
