"""The theorem's quantities, for checking a run against the paper: the commands' analytic bounds,
the Lyapunov function V1 and its V1max, and angle wrapping for display. Pure numpy like
``control``, whose coordination function they use; no robot needs them to run.
"""

from __future__ import annotations

import numpy as np

from zflock.agent.control import coordination, phi_max
from zflock.config import LawParams


def speed_bound(n_neighbours: np.ndarray | int, n_obstacles: np.ndarray | int, p: LawParams) -> np.ndarray:
    """|u_i| <= (n_i + n_obs,i)(max|phi| + M1): each edge adds one bounded gradient and one sigma1 (paper, Remark after Thm 3.1)."""
    return (np.asarray(n_neighbours) + np.asarray(n_obstacles)) * (phi_max(p) + p.M1)


def heading_bound(theta_r_ddot: np.ndarray | float, heading_spread: np.ndarray | float, p: LawParams) -> np.ndarray:
    """|tau_i| <= |theta_r''| + M2 + k_theta * spread, spread = max(|theta_i - theta_j|, |theta_i - theta_r|).

    The bracket divided by (n_i + 1) is an average of n_i + 1 differences. The paper takes all
    headings in [-pi, pi], i.e. spread <= 2 pi (Remark after Thm 3.2).
    """
    return np.abs(theta_r_ddot) + p.M2 + p.k_theta * np.asarray(heading_spread)


def lyapunov_v1(r_edges: np.ndarray, v: np.ndarray, p: LawParams) -> float:
    """V1 = 1/2 sum_i sum_{j in N_i} U(r_ij) + 1/2 sum_i v_i^2 over directed edges r_edges (E,) and speeds v (N,)."""
    return 0.5 * float(np.sum(coordination(r_edges, p))) + 0.5 * float(np.dot(v, v))


def v1_max(v0: np.ndarray, p: LawParams) -> float:
    """The paper's V1max = 1/2 sum v_i(0)^2 + N(N-1)/2 U(R0 - eps2) (MAIN RESULTS)."""
    n = v0.shape[0]
    return 0.5 * float(np.dot(v0, v0)) + n * (n - 1) / 2.0 * float(coordination(np.array([p.R - p.eps2]), p)[0])


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Wrap to (-pi, pi]: for display and metrics only, never inside the laws."""
    return np.angle(np.exp(1j * np.asarray(x, dtype=float)))

