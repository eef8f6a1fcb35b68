"""The paper's bounds on the commands, derived here from its formulas (and READINGS.md), not from
``zflock.agent``: the tests compare the code's ``bounds``/``Goals`` with these.

- Speed law (paper, eq. proto.1sdesign.speed; Remark after Thm 3.1): each edge adds one gradient
  term ``-grad U . e(theta_i)``, at most max|phi| since |e| = 1, and one ``-sigma1``, at most M1:
  |u_i| <= n_i (max|phi| + M1). Obstacle agents add edges of the same form (repulsive branch only).
- phi (SIMULATION section, READINGS scaling): p1 exp(-(s - s0)^2 / (h1^2 - (s - s0)^2)) on (r0, a),
  peak |p1| at s0; p1 = -U_M / (h1 I0), p2 = U_M / (h2 I0), h1 = (a - r0)/2, h2 = (R0 - A)/2,
  I0 = integral_{-1}^{1} exp(-x^2 / (1 - x^2)) dx ~ 1.20690. So max|phi| = max(|p1|, |p2|).
- Heading law (eq. tauidesign; Remark after Thm 3.2): |tau_i| <= |theta_r''| + M2 + k_theta s,
  s the largest of |theta_i - theta_j| (j in N_i) and |theta_i - theta_r| (the bracket over
  n_i + 1 is an average of n_i + 1 differences); with headings in [-pi, pi], s <= 2 pi.
"""

from __future__ import annotations

import math

import numpy as np

# Trapezoid rule on a fine grid: the integrand is C-infinity with every derivative 0 at +-1, so
# it converges far faster than its O(h^2) (a different quadrature from the code's Gauss-Legendre).
_X = np.linspace(-1.0, 1.0, 40_001)[1:-1]
I0 = float(np.trapezoid(np.exp(-(_X**2) / (1.0 - _X**2)), _X))


def bump_peaks(p) -> tuple[float, float]:
    """(p1, p2) of the paper's phi for parameters ``p`` (r0, a, A, R0, U_M)."""
    h1, h2 = (p.a - p.r0) / 2.0, (p.R0 - p.A) / 2.0
    return -p.U_M / (h1 * I0), p.U_M / (h2 * I0)


def phi_max(p) -> float:
    return max(abs(x) for x in bump_peaks(p))


def speed_bound(n_edges, p):
    """|u_i| <= n_i (max|phi| + M1), n_i counting robot neighbours and sensed obstacle agents."""
    return np.asarray(n_edges) * (phi_max(p) + p.M1)


def heading_bound(theta_r_ddot, spread, p):
    """|tau_i| <= |theta_r''| + M2 + k_theta * spread."""
    return np.abs(theta_r_ddot) + p.M2 + p.k_theta * np.asarray(spread)


def flock_bounds(robots: int, obstacles: int, max_ref_ddot: float, p) -> tuple[float, float]:
    """The run-wide bounds ``Goals`` reports: every other robot a neighbour, every obstacle sensed, headings in [-pi, pi]."""
    return float(speed_bound(max(robots - 1, 0) + obstacles, p)), float(heading_bound(max_ref_ddot, 2 * math.pi, p))
