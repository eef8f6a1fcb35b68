"""The robots' physics: the second-order unicycle q' = v e(theta), theta' = w, v' = u, w' = tau.

Pure numpy, vectorised over robots. Commands are held constant over a step (zero-order hold, as
a digital controller applies them) and the state is integrated with classical RK4.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from zflock.layouts import State


def _derivative(s: np.ndarray, u: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """s: (5, N) rows x, y, theta, v, w -> ds/dt (5, N)."""
    _, _, theta, v, w = s
    e = np.exp(1j * theta)  # cos and sin in one pass: the step's most expensive part at large N
    return np.stack([v * e.real, v * e.imag, w, u, tau])


def rk4_step(state: State, u: np.ndarray, tau: np.ndarray, dt: float) -> State:
    """One RK4 step of length dt [s] under zero-order-hold commands u, tau (N,)."""
    s = np.stack(state)  # (5, N)
    k1 = _derivative(s, u, tau)
    k2 = _derivative(s + 0.5 * dt * k1, u, tau)
    k3 = _derivative(s + 0.5 * dt * k2, u, tau)
    k4 = _derivative(s + dt * k3, u, tau)
    nxt = s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return State(*nxt)


class Clipped(NamedTuple):
    u: np.ndarray  # (N,) applied
    tau: np.ndarray  # (N,) applied
    u_clipped: np.ndarray  # (N,) bool: the command exceeded u_max
    tau_clipped: np.ndarray  # (N,) bool


def apply_limits(u: np.ndarray, tau: np.ndarray, u_max: float, tau_max: float) -> Clipped:
    """Actuator limits: clip |u| <= u_max, |tau| <= tau_max and say which commands were clipped.

    A non-finite command (NaN or inf from a faulty controller) is applied as 0 and counted as clipped.
    """
    bad_u = ~np.isfinite(u)
    bad_tau = ~np.isfinite(tau)
    u_ok = np.where(bad_u, 0.0, u)
    tau_ok = np.where(bad_tau, 0.0, tau)
    u_out = np.clip(u_ok, -u_max, u_max)
    tau_out = np.clip(tau_ok, -tau_max, tau_max)
    return Clipped(u_out, tau_out, bad_u | (u_out != u_ok), bad_tau | (tau_out != tau_ok))


def braking_commands(v: np.ndarray, w: np.ndarray, dt: float, u_max: float, tau_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The world's command for a robot with no fresh one: drive v and w to zero, (u, tau) (B,).

    u = -clip(v / dt, -u_max, u_max), tau = -clip(w / dt, -tau_max, tau_max). Why this law: under
    zero-order hold v' = u is constant over the step and RK4 integrates it exactly, so
    v_{k+1} = v_k + u dt lies between 0 and v_k: it never overshoots zero (no sign flip, no
    oscillation), stops in one step when the actuator limits allow it (they are infinite by
    default: the model's stop is then immediate) and otherwise decelerates at the limit, which
    ``apply_limits`` leaves unclipped. Likewise w and tau. A real site sets ``[limits]``.
    """
    return -np.clip(v / dt, -u_max, u_max), -np.clip(w / dt, -tau_max, tau_max)
