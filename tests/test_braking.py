"""The world brakes a robot that has no fresh command, records it, and the analysis shows it.

- The law (``world.physics.braking_commands``): never overshoots zero, respects the limits,
  stops in one step when they allow; ``world.tick.world_commands`` leaves a robot that commands
  on time untouched and brakes the stale and the absent.
- Real processes, realtime: a robot SIGSTOPped for 5 s of the world's time is braked from
  ``stale_after`` after its last command until it commands again; ``zflock analyze --json``
  says so and its recorded speed is zero while braked.
- Real processes, lockstep: a robot SIGKILLed mid-run is braked from the tick after its last
  command, its recorded v is zero from the next tick on, and the run ends done.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import msgspec
import numpy as np
import pytest
import zenoh
from helpers import CLI, children_of, client_conf, cmdline, stop_all, until, write_scenario

from zflock import keys, protocol
from zflock.config import Limits, load_scenario
from zflock.layouts import State
from zflock.recording import open_recording
from zflock.world import tick
from zflock.world.physics import braking_commands, rk4_step

DT = 0.01


# --------------------------------------------------------------------------- the law (pure)


@pytest.mark.parametrize("u_max, tau_max", [(np.inf, np.inf), (2.0, 3.0), (0.05, 0.1)])
def test_braking_never_overshoots_zero_respects_the_limits_and_comes_to_rest(u_max, tau_max):
    """Mutants killed: the sign of the brake flipped (speeds grow), no clip (|u| > u_max),
    a brake that overshoots (u = -2 v / dt: v flips sign), one that never reaches zero (u = -v)."""
    rng = np.random.default_rng(7)
    v, w = rng.uniform(-1.0, 1.0, 50), rng.uniform(-3.0, 3.0, 50)
    s = State(rng.uniform(-5, 5, 50), rng.uniform(-5, 5, 50), rng.uniform(-3, 3, 50), v, w)
    steps = int(np.ceil(max(np.abs(v).max() / u_max, np.abs(w).max() / tau_max) / DT)) + 1  # at the limit, then the rest
    for k in range(steps):
        u, tau = braking_commands(s.v, s.w, DT, u_max, tau_max)
        assert np.all(np.abs(u) <= u_max) and np.all(np.abs(tau) <= tau_max), f"limits {u_max}, {tau_max}: |u| {np.abs(u).max()}, |tau| {np.abs(tau).max()}"
        nxt = rk4_step(s, u, tau, DT)
        tol = 1e-12
        assert np.all(nxt.v * s.v >= -tol) and np.all(np.abs(nxt.v) <= np.abs(s.v) + tol), f"step {k}: v {s.v[:3]} -> {nxt.v[:3]} (limits {u_max}, {tau_max})"
        assert np.all(nxt.w * s.w >= -tol) and np.all(np.abs(nxt.w) <= np.abs(s.w) + tol), f"step {k}: w {s.w[:3]} -> {nxt.w[:3]}"
        s = nxt
    rest = np.abs(s.v).max(), np.abs(s.w).max()
    assert max(rest) < 1e-12, f"after {steps} steps at limits {u_max}, {tau_max}: max |v|, |w| {rest}"
    if u_max == np.inf:
        v0, w0 = np.array([0.7]), np.array([-2.0])
        one = rk4_step(State(v0 * 0, v0 * 0, v0 * 0, v0, w0), *braking_commands(v0, w0, DT, u_max, tau_max), DT)
        assert abs(one.v[0]) < 1e-12 and abs(one.w[0]) < 1e-12, f"unlimited actuators stop in one step: v {one.v[0]}, w {one.w[0]}"


def _cmd(i: int, k: int, u: float, tau: float, nbs: list[int]) -> protocol.Command:
    return protocol.Command(run="r", tick=k, t_ns=0, id=i, u=u, tau=tau, neighbours=nbs, neighbour_ticks=[k] * len(nbs), seq=k)


def test_world_commands_keep_fresh_commands_and_brake_the_stale_and_the_absent():
    """Robot 0 fresh (its u, tau bit for bit, its edges in the graph), robot 1 stale (tick below
    ``oldest``), robot 2 absent: 1 and 2 braked, without edges. Mutants killed: a fresh command
    braked or altered, a stale one applied (the 5-s coast), an absent robot held at zero."""
    st = State(np.zeros(3), np.zeros(3), np.zeros(3), np.array([0.3, 0.5, -0.2]), np.array([0.1, -0.4, 0.6]))
    cmds = {0: _cmd(0, 10, 0.123456789, -0.5, [1, 2]), 1: _cmd(1, 4, 1.0, 1.0, [0])}
    c = tick.world_commands(st, cmds, 5, Limits(), DT)
    assert (c.u[0], c.tau[0]) == (0.123456789, -0.5), f"fresh command changed: {c}"
    assert c.braked == [1, 2] and (c.src, c.dst) == ([0, 0], [1, 2]), f"braked {c.braked}, edges {c.src} -> {c.dst}"
    np.testing.assert_allclose(c.u[1:], -st.v[1:] / DT, err_msg=f"{c}")
    np.testing.assert_allclose(c.tau[1:], -st.w[1:] / DT, err_msg=f"{c}")
    lim = tick.world_commands(st, cmds, 5, Limits(u_max=1.0, tau_max=2.0), DT)
    assert lim.u.tolist()[1:] == [-1.0, 1.0] and lim.tau.tolist()[1:] == [2.0, -2.0], f"limited brake: {lim}"
    everyone = tick.world_commands(st, {i: _cmd(i, 5, 0.1 * i, 0.2, []) for i in range(3)}, 5, Limits(), DT)
    assert everyone.braked == [] and everyone.u.tolist() == [0.0, 0.1, 0.2], f"all fresh: {everyone}"


def test_the_brake_starts_exactly_where_the_command_gate_stops_admitting():
    """Realtime: a robot stuck on the odometry of tick 100 keeps sending commands of tick 100 (seq
    going on). The world's CommandGate admits them while 100 >= k - W and refuses them as
    ``off_window`` after; the world applies them exactly while admissible and brakes from the
    first refused tick on, so a refused command never keeps the older one alive. Mutants killed:
    a brake window other than the gate's (off by one, by a factor), stale commands applied."""
    from zflock.errors import ProtocolError
    from zflock.nodes.plausibility import CommandGate

    window = 50
    gate = CommandGate(window, 50.0)
    st = State(np.zeros(1), np.zeros(1), np.zeros(1), np.array([0.4]), np.array([0.2]))
    latest: dict[int, protocol.Command] = {}
    admitted, applied = [], []
    for k in range(100, 100 + 3 * window):
        msg = _cmd(0, 100, 0.3, 0.1, [])
        msg.seq = k
        try:
            gate.admit(msg, k, k * 0.01)
            latest[0] = msg
            admitted.append(k)
        except ProtocolError as exc:
            assert exc.reason == "off_window", f"tick {k}: {exc}"
        if not tick.world_commands(st, latest, k - gate.window, Limits(), DT).braked:
            applied.append(k)
    want = list(range(100, 100 + window + 1))
    assert admitted == want and applied == want, f"W {window}: admitted at {admitted[0]}..{admitted[-1]}, applied at {applied[:1]}..{applied[-1:]}"


def test_braking_is_counted_every_tick_and_logged_at_most_once_a_second(caplog):
    """A hijacker racing robot 7 toggles its brake every tick: every braked tick and every stretch
    is counted, the log gets at most one line per BRAKE_LOG_S, and the last change is logged once
    that has passed. Mutants killed: a log line per tick (a flood in world.log), a change lost."""
    import logging

    from zflock.world.members import BRAKE_LOG_S, Braking

    log = logging.getLogger("test_braking")
    b, counters = Braking(), {}
    with caplog.at_level(logging.INFO, logger="test_braking"):
        for k in range(300):  # 3 s at 100 ticks/s
            b.update([7] if k % 2 == 0 else [], k, counters, log, t=k * 0.01)
        for k in range(300, 500):  # then robot 7 commands on time
            b.update([], k, counters, log, t=k * 0.01)
    lines = [r.getMessage() for r in caplog.records]
    assert counters == {"braked_ticks": 150, "brakings": 150}, counters
    assert len(lines) <= 3 / BRAKE_LOG_S + 2, f"{len(lines)} lines: {lines[:5]}"
    assert lines and "no longer braked" in lines[-1], lines


# --------------------------------------------------------------------------- the analysis of a recording


def _record_braked_run(path, scn) -> None:
    """3 robots, 200 lockstep ticks: 0 and 1 fly north at 5 m/s heading theta_r; robot 2 sits at
    (0, 4) heading 0, braked at ticks 0-49 and 55-199 (the graph of tick 150 missing, as if the
    recorder lost it), commanding (its edges to 0 in the graph) at 50-54. Robot 0 passes through it."""
    from zflock.recording import Recorder, RunInfo

    run, dt = "brk", scn.timing.dt
    with Recorder(path, RunInfo.for_scenario(scn, run, "lockstep")) as rec:
        for k in range(200):
            t_ns = round(k * dt * 1e9)
            for i, (x, y, th, v) in enumerate([(0.0, 5.0 * k * dt, np.pi / 2, 5.0), (3.0, 5.0 * k * dt, np.pi / 2, 5.0), (0.0, 4.0, 0.0, 0.0)]):
                rec.write(keys.odom(run, i), protocol.Odometry(run=run, tick=k, t_ns=t_ns, id=i, x=x, y=y, theta=th, v=v, w=0.0, u=0.0, tau=0.0))
            commanding = 50 <= k < 55
            src, dst = ([0, 0, 1, 2], [1, 2, 0, 0]) if commanding else ([0, 1], [1, 0])
            if k != 150:
                rec.write(keys.graph(run), protocol.Graph(run=run, tick=k, t_ns=t_ns, src=src, dst=dst, braked=[] if commanding else [2]))


def test_analysis_reports_braking_and_leaves_braked_robots_out_of_the_flocks_goals(tmp_path):
    """A real MCAP written by the Recorder, read back by ``zflock analyze`` (library and CLI --json).
    Braking per robot: 194 recorded braked ticks, two stretches, the longest 1.45 s (ticks 55-199:
    a graph the recorder missed does not break it). Goals: robot 2 counts only at ticks 50-54,
    so headings and speeds converge at 0.55 s exactly and the graph stays connected; its body
    still counts in the distances (robot 0 runs through it: collisions). Mutants killed: braked
    robots counted in the flock's goals (never converged, disconnected), braked bodies dropped
    from the minimum distance (no collision), a missing graph taken as "not braked" (t 1.51 s,
    disconnected), stretches not bridged (longest 0.95 s)."""
    from zflock.tools.analysis import analyze, report

    scn = load_scenario("paper-free", duration=2.0)
    scn = msgspec.structs.replace(scn, init=msgspec.structs.replace(scn.init, robots=3))
    mcap = tmp_path / "braked.mcap"
    _record_braked_run(mcap, scn)
    a = analyze(mcap)
    b = a.as_json()["braking"]
    r2 = b["robots"].get("2")
    assert set(b["robots"]) == {"2"} and r2 is not None, f"braking {b}"
    assert (r2["ticks"], r2["stretches"], r2["first_tick"], r2["last_tick"]) == (194, 2, 0, 199), f"braking {b}"
    assert r2["longest_s"] == pytest.approx(1.45) and b["total_ticks"] == 194 and b["total_s"] == pytest.approx(1.94), f"braking {b}"
    g = a.goals
    assert (g.t_heading_s, g.t_speed_s, g.connected) == (0.55, 0.55, True), f"goals {g}"
    assert g.d_min < 0.1 and g.collisions >= 30, f"robot 0 runs through braked robot 2: d_min {g.d_min}, collisions {g.collisions}"
    text = report(a)
    assert "braked by the world" in text and "robot 2 194 ticks (longest 1.45 s)" in text, text
    cli = subprocess.run([*CLI, "analyze", str(mcap), "--json"], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0 and json.loads(cli.stdout)["braking"] == b, f"zflock analyze --json: {cli.stderr[-2000:]}"


# --------------------------------------------------------------------------- real processes


def _world_of(launcher: subprocess.Popen) -> tuple[str, str]:
    """(run id, router endpoint) from the world's command line."""
    world = until(lambda: next((p for p in children_of(launcher.pid) if "world" in cmdline(p)[3:4]), None), 60, "the world process")
    argv = cmdline(world)
    return argv[argv.index("--run") + 1], argv[argv.index("-e") + 1]


def _robot_pid(launcher: subprocess.Popen, rid: int) -> int:
    def find():
        return next((p for p in children_of(launcher.pid) if cmdline(p)[3:4] == ["agent"] and cmdline(p)[cmdline(p).index("--id") + 1] == str(rid)), None)

    return until(find, 60, f"robot {rid}'s process")


class _Status:
    """The world's status as a client of the run's router sees it (latest tick and state)."""

    def __init__(self, session: zenoh.Session, run: str) -> None:
        self.sub = session.declare_subscriber(keys.status(run), zenoh.handlers.FifoChannel(100_000))
        self.dec = protocol.decoder(protocol.WorldStatus)
        self.last: protocol.WorldStatus | None = None

    def tick(self) -> int:
        while (s := self.sub.try_recv()) is not None:
            self.last = self.dec.decode(s.payload.to_bytes())
        return -1 if self.last is None or self.last.state != "running" else self.last.tick


def _launch(tmp_path, scn_path, robots: int) -> subprocess.Popen:
    return subprocess.Popen(
        [*CLI, "run", str(scn_path), "--robots", str(robots), "--out", str(tmp_path / "out"), "--json"],
        stdout=subprocess.PIPE, stderr=open(tmp_path / "launcher.err", "wb"),
    )


def _finish(launcher: subprocess.Popen, tmp_path) -> tuple[dict, object]:
    out, _ = launcher.communicate(timeout=300)
    err = (tmp_path / "launcher.err").read_text()[-3000:]
    assert launcher.returncode == 0, f"zflock run rc={launcher.returncode}: {err}"
    g = json.loads(out.decode().strip().splitlines()[-1])
    mcap = next((tmp_path / "out").glob("*/run.mcap"))
    return g, open_recording(mcap)


def _robot_series(rec, rid: int, applied: dict | None = None, sent: dict | None = None) -> tuple[dict[int, float], list[tuple[int, int]]]:
    """Robot ``rid``'s recorded odometry v per tick, and its commands as (tick, wall time the recorder wrote it).
    If given, ``applied`` gets per odometry tick the (u, tau) the world applied over the step before
    it, and ``sent`` per command tick every (u, tau) sent with it (realtime: a control step
    without a newer odometry commands on the same tick again, with a new seq)."""
    v: dict[int, float] = {}
    cmds: list[tuple[int, int]] = []
    run = rec.info.run
    dec = protocol.decoder()
    for _topic, payload, _log_t, pub_t in rec.messages([keys.channel(keys.odom(run, 0)), keys.channel(keys.cmd(run, 0))]):
        m = dec.decode(payload)
        if m.id != rid:
            continue
        if isinstance(m, protocol.Odometry):
            v[m.tick] = m.v
            if applied is not None:
                applied[m.tick] = (m.u, m.tau)
        else:
            cmds.append((m.tick, pub_t))
            if sent is not None:
                sent.setdefault(m.tick, set()).add((m.u, m.tau))
    return v, cmds


@pytest.mark.timeout(300)
def test_lockstep_robot_killed_mid_run_is_braked_to_rest_and_the_run_ends_done(tmp_path):
    """SIGKILL robot 2 after tick 150 of a 6-robot lockstep run: the graph of every tick after its
    last command lists it braked (the analysis: one stretch from there to the last tick), its
    recorded v is 0 from the tick after the first braked one, nobody else is braked, and the run
    ends done. Mutants killed: braking disabled (v held: the body coasts), braking only after
    robot_timeout (first braked tick late), fresh robots braked, the brake's sign flipped."""
    scn = load_scenario("paper-free")
    path = write_scenario(tmp_path / "ls.toml", scn, duration=8.0)
    launcher = _launch(tmp_path, path, 6)
    try:
        run, endpoint = _world_of(launcher)
        victim = _robot_pid(launcher, 2)
        with zenoh.open(client_conf(endpoint)) as s:
            status = _Status(s, run)
            killed_at = until(lambda: (t := status.tick()) > 150 and t, 120, "the lockstep run past tick 150")
            os.kill(victim, signal.SIGKILL)
        g, rec = _finish(launcher, tmp_path)
    finally:
        stop_all(launcher)
    ticks = round(8.0 / scn.timing.dt)
    v, cmds = _robot_series(rec, 2)
    last_cmd = max(t for t, _ in cmds)
    b = g["braking"]
    label = f"killed after status tick {killed_at}; robot 2's last command tick {last_cmd}; braking {b}"
    assert g["recording"]["status"]["state"] == "done", f"{label}: {g['recording']['status']}"
    assert set(b["robots"]) == {"2"}, label
    r2 = b["robots"]["2"]
    assert (r2["first_tick"], r2["last_tick"], r2["stretches"]) == (last_cmd + 1, ticks - 1, 1), label
    assert r2["ticks"] == ticks - 1 - last_cmd and r2["longest_s"] == pytest.approx((ticks - 1 - last_cmd) * scn.timing.dt), label
    assert abs(v[last_cmd]) > 1e-3, f"{label}: robot 2 was not moving (v {v[last_cmd]}): the test shows nothing"
    still = {k: v[k] for k in range(last_cmd + 2, ticks) if abs(v[k]) > 1e-9}
    assert not still, f"{label}: robot 2 still moving while braked at ticks {sorted(still)[:5]} (v {list(still.values())[:5]})"


@pytest.mark.timeout(300)
def test_realtime_robot_frozen_for_5_s_is_braked_and_shown_by_the_analysis(tmp_path):
    """SIGSTOP robot 2 of a 6-robot realtime run for 500 world ticks (5 simulated s), then SIGCONT.
    With stale_after = 1.5 s (W = 150 ticks) the world brakes it from tick a + W + 1 (a: its last
    command's tick) until it commands again, ~3.5 s; ``zflock analyze --json`` reports that one
    stretch and nobody else, and its recorded v is 0 while braked. Mutants killed: braking disabled
    (v held for 500 ticks, nothing reported), the stale window off by a factor 2 either way
    (first braked tick a + 301 or a + 76, 2.0 or 4.25 s), fresh robots braked."""
    scn = load_scenario("paper-free")
    path = write_scenario(tmp_path / "rt.toml", scn, duration=12.0, mode="realtime", stale_after=1.5, brake_after=1.5)
    hz = scn.runtime.world_hz
    window = round(1.5 * hz)
    launcher = _launch(tmp_path, path, 6)
    try:
        run, endpoint = _world_of(launcher)
        victim = _robot_pid(launcher, 2)
        with zenoh.open(client_conf(endpoint)) as s:
            status = _Status(s, run)
            t_stop = until(lambda: (t := status.tick()) > 200 and t, 120, "the realtime run past tick 200")
            os.kill(victim, signal.SIGSTOP)
            try:
                t_cont = until(lambda: (t := status.tick()) >= t_stop + 5 * hz and t, 60, "5 s of the world's time")
            finally:
                os.kill(victim, signal.SIGCONT)
                cont_ns = time.time_ns()
        g, rec = _finish(launcher, tmp_path)
    finally:
        stop_all(launcher)
    applied: dict[int, tuple[float, float]] = {}
    sent: dict[int, set[tuple[float, float]]] = {}
    v, cmds = _robot_series(rec, 2, applied, sent)
    b = g["braking"]
    # Its last command before the stop (what it sends on waking, from odometry queued while it
    # slept, the recorder writes after the SIGCONT).
    before = max(t for t, written in cmds if written < cont_ns)
    label = f"SIGSTOP at status tick {t_stop}, SIGCONT at {t_cont}; robot 2's last command before: tick {before}; braking {b}"
    assert set(b["robots"]) == {"2"}, label
    r2 = b["robots"]["2"]
    # The last command the world held: the one it applied over the step before the brake (odometry
    # of first_tick carries it). Under load a realtime command can reach the recorder and not the
    # world (DROP), so this, not the recorder's last, is where the window counts from. Odometry
    # comes every odometry_every ticks: the latest at or before first_tick carries it (a frozen
    # robot's command is held for the whole stale window, so the step before is the same one).
    held = applied[max(t for t in applied if t <= r2["first_tick"])]
    a = max((t for t, ucs in sent.items() if held in ucs and t <= before), default=None)
    label += f"; applied before the brake {held}, the world's last command tick {a}"
    assert r2["stretches"] == 1 and a is not None and abs(r2["first_tick"] - (a + window + 1)) <= 1, label
    want_s = (t_cont - t_stop) / hz - 1.5
    assert want_s - 0.3 <= r2["longest_s"] <= want_s + 0.5, f"{label}: braked {r2['longest_s']:.2f} s, want {want_s:.2f} s"
    # Paper-free's flock keeps its mean initial speed (~0.03 m/s in lockstep; realtime's delays move
    # that consensus to -0.005..0.02 run to run): any |v| far above the braked 1e-9 shows the brake.
    assert abs(v[before]) > 1e-5, f"{label}: robot 2 was not moving (v {v[before]}): the test shows nothing"
    braked_v = [abs(v[k]) for k in range(r2["first_tick"] + 1, r2["last_tick"] + 1) if k in v]
    assert braked_v and max(braked_v) < 1e-9, f"{label}: robot 2's |v| while braked up to {max(braked_v, default=None)}"
