"""``python -m zflock.tools.bench.robot_tick``: one robot's lockstep tick, phase by phase, in this process.

The inputs are a recorded run: ``zflock sim`` of the scenario (paper-free by default) is run with
an in-memory recorder, so every robot's odometry and projection agents per tick are the messages
a distributed lockstep run sends, and the commands the sim recorded are what each robot must
compute. Every robot is then replayed tick by tick, round robin as the lockstep flock runs, with
its own ``Intake``, ``Screen``, ``LockstepInbox``, ``RxLog`` and ``Brain``: its odometry, and the
encoded ``RobotState`` of every robot whose grid cell it subscribes to (cells of
``R + subscribe_margin`` around where it last subscribed, re-subscribing after margin/2, as
``agent.receive`` does; no Zenoh: the router's filtering is done before the clock starts).

Each phase of ``agent.node.Robot.lockstep_tick`` is timed (``perf_counter_ns``), in us per robot
tick, warm (the replay as it is) and cold (after every robot tick a buffer larger than the L2
cache is written, untimed, as a switch to another process would leave the caches).

An untimed pass counts per phase the numpy calls (``np.*`` of the law modules through a counting
proxy, ndarray methods through ``sys.setprofile``; not operators) and the Python calls. Every
decision must equal the sim's command (u, tau, neighbours), as a lockstep run does (else exit 1).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import io
import logging
import math
import sys
import time
import types
from collections.abc import Callable

import msgspec
import numpy as np

from zflock import keys, protocol
from zflock.agent import brain as brain_mod
from zflock.agent import control, robust
from zflock.agent.brain import Brain
from zflock.agent.inbox import LockstepInbox, RxLog, Screen
from zflock.config import Scenario, load_scenario, with_overrides
from zflock.nodes.runner import Drops
from zflock.world.sim import simulate

RUN = "bench"
SENT_NS = 1_765_000_000_000_000_000
EVICT_BYTES = 8 << 20  # > L2 (2 MiB per core here): what another process's tick leaves behind
PHASES = (
    ("odom", "odom: Intake.take + Screen.odom"),
    ("state_out", "own state: build + encode"),
    ("beta", "beta: Intake.take + agents_for"),
    ("intake", "states: Intake.take"),
    ("inbox_add", "states: LockstepInbox.add (Screen)"),
    ("rx_add", "states: RxLog.add"),
    ("inbox_take", "LockstepInbox.heard + take"),
    ("decide", "Brain.decide"),
    ("cmd_out", "cmd + rx: build + encode"),
    ("expected", "next tick's expected set"),
)


class _Capture:
    """A recorder that keeps the messages ``simulate`` writes: per tick, per robot."""

    def __init__(self) -> None:
        self.odom: dict[int, dict[int, protocol.Odometry]] = collections.defaultdict(dict)
        self.beta: dict[int, dict[int, protocol.ProjectionAgents]] = collections.defaultdict(dict)
        self.cmd: dict[int, dict[int, protocol.Command]] = collections.defaultdict(dict)

    def write(self, key: str, msg: protocol.Message) -> None:
        kind = keys.parse(key).kind
        if kind in ("odom", "beta", "cmd"):
            getattr(self, kind)[msg.tick][msg.id] = msg


class _Inputs:
    """The encoded samples of a run, as the robots receive them."""

    def __init__(self, scn: Scenario, cap: _Capture, ticks: int) -> None:
        enc = protocol.encode
        n = scn.robots
        self.ticks = ticks
        self.odom = [[enc(cap.odom[k][i]) for i in range(n)] for k in range(ticks)]
        self.odom_msg = [[cap.odom[k][i] for i in range(n)] for k in range(ticks)]
        self.beta = [{i: enc(m) for i, m in cap.beta.get(k, {}).items()} for k in range(ticks)]
        self.cmd = [[cap.cmd[k][i] for i in range(n)] for k in range(ticks)]
        cs = scn.runtime.cell_size
        self.states: list[list[tuple[keys.Cell, str, bytes]]] = []
        for k in range(ticks):
            row = []
            for i in range(n):
                o = cap.odom[k][i]
                st = protocol.RobotState(run=RUN, tick=k, t_ns=o.t_ns, id=i, x=o.x, y=o.y, theta=o.theta, v=o.v, w=o.w, sent_ns=SENT_NS)
                cell = keys.cell_of(o.x, o.y, cs)
                row.append((cell, keys.state(RUN, cell, i), enc(st)))
            self.states.append(row)


def record(scn: Scenario, ticks: int) -> _Inputs:
    """``zflock sim`` of ``scn`` for ``ticks`` ticks, its messages encoded as a lockstep run sends them."""
    dt = scn.timing.dt
    scn = msgspec.structs.replace(scn, timing=msgspec.structs.replace(scn.timing, duration=ticks * dt))
    cap = _Capture()
    with contextlib.redirect_stderr(io.StringIO()):  # precondition warnings, if any
        simulate(scn, recorder=cap, run=RUN)
    return _Inputs(scn, cap, ticks)


class _Robot:
    """One robot's receive side and brain, as ``agent.receive.Receiver`` and ``agent.node.Robot`` hold them."""

    def __init__(self, scn: Scenario, rid: int, x: float, y: float) -> None:
        drops = Drops(logging.getLogger("bench.robot_tick"), interval_s=1e9)
        self.id = rid
        self.drops = drops
        self.intake = protocol.Intake(RUN, scn.robots, len(scn.obstacles))
        self.screen = Screen(scn, drops)
        self.inbox = LockstepInbox(drops, self.screen)
        self.rx = RxLog()
        self.brain = Brain(rid, scn)
        rt = scn.runtime
        self.radius, self.margin, self.cs = scn.params.R + rt.subscribe_margin, rt.subscribe_margin, rt.cell_size
        self.near = scn.params.R + rt.subscribe_margin / 4
        self.expected: set[int] = set()
        self.ticks = 0
        self.subscribe(x, y)

    def subscribe(self, x: float, y: float) -> None:
        self.cells = keys.cells_in_range(x, y, self.radius, self.cs)
        self.sub_at = (x, y)

    def moved(self, x: float, y: float) -> bool:
        return math.hypot(x - self.sub_at[0], y - self.sub_at[1]) > self.margin / 2


class _Clock:
    """Per-phase nanoseconds; ``lap(name)`` charges the time since the last lap to ``name`` (once per phase and robot tick)."""

    def __init__(self) -> None:
        self.ns: dict[str, list[int]] = collections.defaultdict(list)
        self.calls: dict[str, int] = collections.defaultdict(int)
        self.t = 0

    def start(self) -> None:
        self.t = time.perf_counter_ns()

    def lap(self, name: str, calls: int = 1) -> None:
        now = time.perf_counter_ns()
        self.ns[name].append(now - self.t)
        self.calls[name] += calls
        self.t = now

    def us(self, name: str, trim: float) -> float:
        """Mean us per robot tick of phase ``name``, its slowest ``trim`` share of ticks left out
        (a tick the scheduler preempted, on a machine shared with other work)."""
        ns = sorted(self.ns[name])
        keep = ns[: max(1, len(ns) - int(len(ns) * trim))]
        return sum(keep) / len(keep) / 1e3


class _Mismatch(Exception):
    pass


# long: one robot tick, phase by phase, in agent.node.Robot.lockstep_tick's order; splitting it would hide that order
def robot_tick(r: _Robot, inp: _Inputs, k: int, clock: _Clock, check: list[str]) -> None:
    """Robot ``r``'s tick ``k``: what ``Robot.lockstep_tick`` does, minus Zenoh, each phase lapped on ``clock``."""
    i = r.id
    odom_key, odom_payload = keys.odom(RUN, i), inp.odom[k][i]
    beta_payload = inp.beta[k].get(i)
    beta_key = keys.beta(RUN, i)
    cells = r.cells
    arriving = [(key, payload) for j, (cell, key, payload) in enumerate(inp.states[k]) if j != i and cell in cells]
    clock.start()
    odom = r.intake.take(odom_key, odom_payload)
    if not r.screen.odom(odom):
        raise _Mismatch(f"robot {i} tick {k}: odometry refused")
    clock.lap("odom")
    r.inbox.tick = k
    protocol.encode(
        protocol.RobotState(
            run=RUN, tick=odom.tick, t_ns=odom.t_ns, id=i, x=odom.x, y=odom.y, theta=odom.theta, v=odom.v, w=odom.w, sent_ns=time.time_ns()
        )
    )
    clock.lap("state_out")
    agents: list = []
    if beta_payload is not None:
        agents = r.intake.take(beta_key, beta_payload).agents
    if len(agents) != odom.beta_count:
        raise _Mismatch(f"robot {i} tick {k}: {len(agents)} agents, odometry says {odom.beta_count}")
    clock.lap("beta", 1 if beta_payload is not None else 0)
    now = time.time_ns()
    take = r.intake.take
    msgs = [take(key, payload) for key, payload in arriving]
    clock.lap("intake", len(msgs))
    added = [m for m in msgs if m.id != i and r.inbox.add(m, True)]
    clock.lap("inbox_add", len(msgs))
    for m in added:
        r.rx.add(m, now)
    clock.lap("rx_add", len(added))
    if k > 0 and r.ticks == 0:
        r.expected = set()
    if r.expected and not r.inbox.heard(max(k - 1, 0), r.expected):
        raise _Mismatch(f"robot {i} tick {k}: expected states missing {r.inbox.missing(max(k - 1, 0), r.expected)}")
    if k == 0:
        neighbours = [s for s in r.inbox.by_tick.get(0, {}).values() if s is not None]
    else:
        neighbours = r.inbox.take(k)
    clock.lap("inbox_take")
    t0 = time.perf_counter_ns()
    d = r.brain.decide(odom, neighbours, agents)
    compute = time.perf_counter_ns() - t0
    clock.lap("decide")
    protocol.encode(
        protocol.Command(
            run=RUN, tick=k, t_ns=odom.t_ns, id=i, u=d.u, tau=d.tau, neighbours=d.neighbours, neighbour_ticks=d.neighbour_ticks,
            obstacles=d.obstacles, theta_ref=d.theta_ref, compute_ns=compute, sent_ns=time.time_ns(), seq=k,
        )
    )
    senders, ticks, ages = r.rx.flush()
    protocol.encode(protocol.RxLog(run=RUN, tick=k, t_ns=odom.t_ns, id=i, senders=senders, sender_ticks=ticks, age_ns=ages))
    clock.lap("cmd_out")
    near = r.near
    r.expected = {s.id for s in neighbours if math.hypot(s.x - odom.x, s.y - odom.y) < near}
    clock.lap("expected")
    r.ticks += 1
    want = inp.cmd[k][i]
    if (d.u, d.tau, d.neighbours, d.obstacles) != (want.u, want.tau, want.neighbours, want.obstacles):
        check.append(f"robot {i} tick {k}: u {d.u!r} tau {d.tau!r} nb {d.neighbours}; sim: u {want.u!r} tau {want.tau!r} nb {want.neighbours}")
    if r.moved(odom.x, odom.y):  # agent.receive.Receiver.resubscribe, untimed (the router's side)
        r.subscribe(odom.x, odom.y)


def replay(scn: Scenario, inp: _Inputs, ticks: int, between: Callable[[], None] | None = None, clock: _Clock | None = None) -> tuple[_Clock, list[str], int]:
    """Every robot through ``ticks`` ticks, round robin; ``between`` after each robot tick (untimed)."""
    clock = clock or _Clock()
    bad: list[str] = []
    robots = [_Robot(scn, i, inp.odom_msg[0][i].x, inp.odom_msg[0][i].y) for i in range(scn.robots)]
    for k in range(ticks):
        for r in robots:
            robot_tick(r, inp, k, clock, bad)
            if between is not None:
                between()
    drops = sum(sum(r.drops.counters.values()) for r in robots)
    return clock, bad, drops


def evictor() -> Callable[[], None]:
    buf = np.zeros(EVICT_BYTES // 8)
    state = [0.0]

    def evict() -> None:
        state[0] += 1.0
        buf.fill(state[0])

    return evict


# --------------------------------------------------------------------------- counting numpy and Python calls


class _CountingNumpy(types.ModuleType):
    """Stands in for ``np`` in the robot's law modules: every ``np.<function>`` call is counted."""

    def __init__(self, counts: Callable[[str], None]) -> None:
        super().__init__("numpy")
        self._count = counts

    def __getattr__(self, name: str):
        obj = getattr(np, name)
        if isinstance(obj, (types.FunctionType, types.BuiltinFunctionType, np.ufunc)):
            count = self._count

            def counted(*a, **kw):
                count("np." + name)
                return obj(*a, **kw)

            return counted
        return obj


def count_calls(scn: Scenario, inp: _Inputs, ticks: int) -> tuple[dict[str, collections.Counter], int]:
    """Per phase: numpy calls by name and Python function calls (a separate, untimed pass)."""
    per: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    pending: collections.Counter = collections.Counter()

    def note(name: str) -> None:
        pending[name] += 1

    def prof(frame, event, arg) -> None:
        if event == "c_call" and isinstance(getattr(arg, "__self__", None), np.ndarray):
            pending["ndarray." + arg.__name__] += 1
        elif event == "call":
            pending["(python calls)"] += 1

    class _Lapping(_Clock):
        def start(self) -> None:
            pending.clear()  # the replay's own bookkeeping between ticks is no phase's
            super().start()

        def lap(self, name: str, calls: int = 1) -> None:
            per[name].update(pending)
            pending.clear()
            super().lap(name, calls)

    proxy = _CountingNumpy(note)
    mods = (control, brain_mod, robust)
    saved = [m.np for m in mods]
    clock = _Lapping()
    try:
        for m in mods:
            m.np = proxy
        sys.setprofile(prof)
        replay(scn, inp, ticks, clock=clock)
    finally:
        sys.setprofile(None)
        for m, s in zip(mods, saved):
            m.np = s
    return per, ticks * scn.robots


# --------------------------------------------------------------------------- the table


def _scenario(args: argparse.Namespace) -> Scenario:
    scn = load_scenario(args.scenario)
    return with_overrides(scn, controller=args.controller) if args.controller else scn


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m zflock.tools.bench.robot_tick", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-free", help="built-in name or TOML path (default paper-free)")
    ap.add_argument("--controller", choices=("plain", "robust"), default=None, help="override [controller] kind")
    ap.add_argument("--ticks", type=int, default=1000, help="ticks replayed warm (every robot; default 1000)")
    ap.add_argument("--cold-ticks", type=int, default=200, help="ticks replayed cold (default 200; 0: skip)")
    ap.add_argument("--count-ticks", type=int, default=50, help="ticks of the counting pass (default 50; 0: skip)")
    ap.add_argument("--repeat", type=int, default=3, help="warm replays; the best per phase is shown (default 3)")
    ap.add_argument("--trim", type=float, default=0.02, help="share of the slowest robot ticks left out per phase (default 0.02)")
    args = ap.parse_args(argv)
    scn = _scenario(args)
    total = max(args.ticks, args.cold_ticks, args.count_ticks, 1)
    t0 = time.perf_counter()
    inp = record(scn, total)
    print(
        f"zflock robot tick benchmark: {scn.name}, {scn.robots} robots, controller {scn.controller.kind}, numpy {np.__version__}, "
        f"msgspec {msgspec.__version__} (inputs: zflock sim, {total} ticks, {time.perf_counter() - t0:.1f} s)"
    )
    bad: list[str] = []
    warm = []
    for _ in range(max(args.repeat, 1)):
        c, b, drops = replay(scn, inp, args.ticks)
        warm.append(c)
        bad += b
    cold = None
    if args.cold_ticks:
        cold, b, _ = replay(scn, inp, args.cold_ticks, between=evictor())
        bad += b
    counts, n_count = count_calls(scn, inp, args.count_ticks) if args.count_ticks else ({}, 1)
    _table(args, scn, warm, cold, counts, n_count)
    if drops:
        print(f"  drops counted by the robots: {drops}")
    if bad:
        print(f"  DECISIONS DIFFER FROM zflock sim: {len(bad)}; first: {bad[0]}")
        return 1
    print("  every decision equals zflock sim's command (u, tau, neighbours, obstacles) bit for bit")
    return 0


def _table(args: argparse.Namespace, scn: Scenario, warm: list[_Clock], cold: _Clock | None, counts: dict, n_count: int) -> None:
    n_warm = args.ticks * scn.robots
    calls = warm[0].calls
    states = calls["intake"] / n_warm
    print(
        f"  {n_warm} robot ticks warm (best of {len(warm)}), {args.cold_ticks * scn.robots} cold; {states:.1f} states in per robot tick; "
        f"us per robot tick, the slowest {args.trim:.0%} of ticks per phase left out"
    )
    head = f"  {'phase':<38} {'warm us':>8} {'cold us':>8} {'calls':>6} {'us/call':>8} {'numpy':>6} {'py calls':>8}"
    print(head)
    print("  " + "-" * (len(head) - 2))
    sums = [0.0, 0.0, 0.0, 0.0]
    for name, label in PHASES:
        w = min(c.us(name, args.trim) for c in warm)
        cd = cold.us(name, args.trim) if cold else math.nan
        per_tick = calls[name] / n_warm
        cnt = counts.get(name, collections.Counter())
        npc = sum(v for k, v in cnt.items() if k.startswith(("np.", "ndarray."))) / n_count
        pyc = cnt.get("(python calls)", 0) / n_count
        per_call = w / per_tick if per_tick else math.nan
        print(f"  {label:<38} {w:>8.1f} {cd:>8.1f} {per_tick:>6.1f} {per_call:>8.2f} {npc:>6.1f} {pyc:>8.1f}")
        for s, v in enumerate((w, cd, npc, pyc)):
            sums[s] += v
    print(f"  {'total':<38} {sums[0]:>8.1f} {sums[1]:>8.1f} {'':>6} {'':>8} {sums[2]:>6.1f} {sums[3]:>8.1f}")
    if counts.get("decide"):
        top = [(k, v / n_count) for k, v in counts["decide"].most_common() if k != "(python calls)"][:12]
        print("  Brain.decide's numpy calls per tick: " + ", ".join(f"{k} {v:.1f}" for k, v in top))


if __name__ == "__main__":
    sys.exit(main())
