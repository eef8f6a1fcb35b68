"""RK4 against closed forms, actuator limits and their clip flags."""

from __future__ import annotations

import math

import numpy as np
import pytest

from zflock.layouts import State
from zflock.world.physics import apply_limits, rk4_step


def _run(state: State, u: np.ndarray, tau: np.ndarray, dt: float, steps: int) -> State:
    for _ in range(steps):
        state = rk4_step(state, u, tau, dt)
    return state


def _state(x, y, theta, v, w) -> State:
    return State(*(np.array(a, dtype=float) for a in (x, y, theta, v, w)))


def test_straight_line_with_constant_acceleration_is_exact():
    """u constant, w = tau = 0: x(t) = x0 + (v0 t + u t^2 / 2) e(theta) -- a quadratic RK4 integrates exactly."""
    s0 = _state([0.0, 1.0, -2.0], [0.0, 2.0, 5.0], [0.0, 1.0, -2.5], [1.0, 0.5, 0.0], [0.0, 0.0, 0.0])
    u = np.array([0.0, 0.2, -0.3])
    dt, steps = 0.01, 1000
    s = _run(s0, u, np.zeros(3), dt, steps)
    t = dt * steps
    dist = s0.v * t + 0.5 * u * t**2
    assert np.allclose(s.x, s0.x + dist * np.cos(s0.theta), atol=1e-11), f"x {s.x}"
    assert np.allclose(s.y, s0.y + dist * np.sin(s0.theta), atol=1e-11), f"y {s.y}"
    assert np.allclose(s.v, s0.v + u * t, atol=1e-12) and np.array_equal(s.theta, s0.theta)


@pytest.mark.parametrize("v, w, theta0", [(1.0, 0.5, 0.0), (0.3, -1.2, 2.0), (2.0, 0.05, -1.0)])
def test_constant_turn_follows_the_circle(v, w, theta0):
    s0 = _state([1.0], [-1.0], [theta0], [v], [w])
    dt, steps = 0.01, 2000
    s = _run(s0, np.zeros(1), np.zeros(1), dt, steps)
    t = dt * steps
    th = theta0 + w * t
    x = 1.0 + v / w * (math.sin(th) - math.sin(theta0))
    y = -1.0 - v / w * (math.cos(th) - math.cos(theta0))
    err = math.hypot(s.x[0] - x, s.y[0] - y)
    # RK4's global error is O(dt^4): (v w^3 dt^4 / 120) t-ish, far below 1e-8 here.
    assert err < 1e-8, f"v={v} w={w}: {err} from the closed form"
    assert s.theta[0] == pytest.approx(th, abs=1e-12) and s.v[0] == v and s.w[0] == w


def test_rk4_error_shrinks_fourth_order():
    """Halving dt divides the error of a turning, accelerating robot by about 16."""
    s0 = _state([0.0], [0.0], [0.3], [0.5], [0.2])
    u, tau = np.array([0.1]), np.array([0.3])
    exact = _run(s0, u, tau, 1e-4, 20000)  # t = 2 s
    errs = []
    for dt in (0.1, 0.05):
        s = _run(s0, u, tau, dt, round(2.0 / dt))
        errs.append(math.hypot(s.x[0] - exact.x[0], s.y[0] - exact.y[0]))
    assert 10 < errs[0] / errs[1] < 22, f"errors {errs}: not fourth order"


def test_limits_clip_and_flag():
    u = np.array([0.5, 3.0, -3.0, 2.0, -2.0])
    tau = np.array([1.5, 0.0, -0.1, -1.6, 1.0])
    c = apply_limits(u, tau, 2.0, 1.5)
    assert np.array_equal(c.u, [0.5, 2.0, -2.0, 2.0, -2.0])
    assert np.array_equal(c.tau, [1.5, 0.0, -0.1, -1.5, 1.0])
    assert c.u_clipped.tolist() == [False, True, True, False, False], "exactly at the limit is not a clip"
    assert c.tau_clipped.tolist() == [False, False, False, True, False]
    assert int(c.u_clipped.sum()) == 2 and int(c.tau_clipped.sum()) == 1


def test_infinite_limits_never_clip():
    u = np.array([1e300, -1e300])
    c = apply_limits(u, u, math.inf, math.inf)
    assert np.array_equal(c.u, u) and not c.u_clipped.any() and not c.tau_clipped.any()


def test_non_finite_command_is_applied_as_zero_and_counted():
    u = np.array([np.nan, 1.0, np.inf])
    tau = np.array([0.5, -np.inf, np.nan])
    c = apply_limits(u, tau, 2.0, math.inf)
    assert np.array_equal(c.u, [0.0, 1.0, 0.0]) and np.array_equal(c.tau, [0.5, 0.0, 0.0])
    assert c.u_clipped.tolist() == [True, False, True] and c.tau_clipped.tolist() == [False, True, True]
    s = rk4_step(_state([0.0] * 3, [0.0] * 3, [0.0] * 3, [1.0] * 3, [0.0] * 3), c.u, c.tau, 0.1)
    assert all(np.all(np.isfinite(a)) for a in s), "a NaN command must not reach the state"
