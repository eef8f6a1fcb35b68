"""A law-free skeleton of zflock's runtime: the floor of the product's shape on this machine.

The same processes (router, world, recorder, one process per robot), the same keys (cell
subscriptions of ``R + margin`` around each robot, ``keys.*``), the same message sizes and
counts per tick (odometry to each robot, in realtime at the control rate; each robot's state and
command, its rx log inside; the world's graph; the recorder subscribed to ``zflock/<run>/**``) and the same congestion control — with the laws, the
validation, the physics and the recording replaced by no-ops: payloads are real encoded messages
built once, sent as bytes, counted on arrival and never decoded. What zflock's runtime costs
beyond this is its own work; ``bench.runtime --parts skeleton,capacity`` reports every figure as
a ratio to the skeleton's, measured in the same benchmark run.

Node programs (started by ``bench.runtime``; ``python -m zflock.tools.bench.skeleton NODE ...``):
``world`` (lockstep barrier on N commands, or a realtime clock), ``agent`` (answers odometry in
lockstep, or a control loop at ``--hz`` in realtime), ``record`` (counts). Each prints one
summary line at its end, which the benchmark parses.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from zflock import keys, protocol
from zflock.nodes.runner import tick_congestion
from zflock.tools.launcher import client_config

END = b""  # the world's last odometry to each robot: the run is over


def _payloads(run: str, neighbours: int = 4, heard: int = 12) -> dict[str, bytes]:
    """Real messages of the sizes zflock sends (floats with full digits, a robot's usual lists)."""
    f = 1.2345678901234567
    kin = dict(run=run, tick=1234, t_ns=12_340_000_000, id=7, x=f, y=-f, theta=f * 2, v=f / 3, w=-f / 7)
    return {
        "odom": protocol.encode(protocol.Odometry(**kin, u=f / 11, tau=-f / 13)),
        "state": protocol.encode(protocol.RobotState(**kin, sent_ns=1_765_000_000_000_000_000)),
        "cmd": protocol.encode(protocol.Command(
            run=run, tick=1234, t_ns=12_340_000_000, id=7, u=f / 11, tau=-f / 13, neighbours=list(range(neighbours)),
            neighbour_ticks=[1233] * neighbours, theta_ref=f, compute_ns=123_456, sent_ns=1_765_000_000_000_000_000, seq=1234,
            rx_senders=list(range(heard)), rx_sender_ticks=[1233] * heard, rx_age_ns=[123_456] * heard,
        )),
        "status": protocol.encode(protocol.WorldStatus(run=run, tick=1234, t_ns=12_340_000_000, state="done", ticks=10_000)),
    }


def world(session: zenoh.Session, args: argparse.Namespace) -> str:
    run, n, cc = args.run, args.robots, tick_congestion(args.mode)
    pay = _payloads(run)
    edges = 4 * n  # a robot's usual neighbour count in the paper's flock
    src, dst = [i // 4 for i in range(edges)], [(i // 4 + 1 + i % 4) % n for i in range(edges)]
    graph_msg = protocol.encode(protocol.Graph(run=run, tick=1234, t_ns=12_340_000_000, src=src, dst=dst))
    odom = [session.declare_publisher(keys.odom(run, i), congestion_control=cc) for i in range(n)]
    graph = session.declare_publisher(keys.graph(run), congestion_control=cc)
    # The end is sent with BLOCK: the recorder stops on it, and a realtime flood may DROP a sample.
    status = session.declare_publisher(keys.status(run), congestion_control=zenoh.CongestionControl.BLOCK)
    cmds = session.declare_subscriber(keys.cmd(run, "*"), zenoh.handlers.FifoChannel(65536))
    alive = session.liveliness().declare_subscriber(f"{keys.run_prefix(run)}/alive/**", zenoh.handlers.FifoChannel(4096), history=True)
    seen: set[str] = set()
    while len(seen) < n + 1:  # every robot and the recorder
        seen.add(str(alive.recv().key_expr))
    print(f"start: {n} robots alive", flush=True)  # the benchmark counts CPU from here
    t0 = time.perf_counter()
    if args.mode == "lockstep":
        for _k in range(args.ticks):
            for p in odom:
                p.put(pay["odom"])
            for _ in range(n):  # the barrier: N commands (the skeleton's robots never die)
                cmds.recv()
            graph.put(graph_msg)
    else:
        period = 1.0 / args.hz
        for k in range(args.ticks):
            delay = t0 + k * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            if k % args.odom_every == 0:  # zflock's world: odometry at the control rate
                for p in odom:
                    p.put(pay["odom"])
            while cmds.try_recv() is not None:
                pass
            graph.put(graph_msg)
    wall = time.perf_counter() - t0
    status.put(pay["status"])
    for p in odom:
        p.put(END)
    return f"done: {args.ticks} ticks in {wall:.3f} s wall"


def agent(session: zenoh.Session, args: argparse.Namespace) -> str:
    run, rid, cc = args.run, args.id, tick_congestion(args.mode)
    pay = _payloads(run)
    remote = zenoh.Locality.REMOTE
    cells = keys.cells_in_range(args.x, args.y, args.radius, args.cell)
    subs = [session.declare_subscriber(keys.state_cell(run, c), zenoh.handlers.FifoChannel(8192)) for c in cells]
    state = session.declare_publisher(keys.state(run, keys.cell_of(args.x, args.y, args.cell), rid), congestion_control=cc, allowed_destination=remote)
    cmd = session.declare_publisher(keys.cmd(run, rid), congestion_control=cc, allowed_destination=remote)
    odom = session.declare_subscriber(keys.odom(run, rid), zenoh.handlers.FifoChannel(8192))
    token = session.liveliness().declare_token(keys.alive_robot(run, rid))  # held: a dropped token is undeclared
    heard = steps = misses = 0

    def step() -> None:
        nonlocal heard
        state.put(pay["state"])
        for s in subs:
            while s.try_recv() is not None:
                heard += 1
        cmd.put(pay["cmd"])

    if args.mode == "lockstep":
        while odom.recv().payload.to_bytes() != END:
            step()
            steps += 1
        token.undeclare()
        return f"steps {steps} misses 0 heard {heard}"
    period = 1.0 / args.hz
    release = time.monotonic()
    started = False
    while True:
        delay = release - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        over = False
        while (o := odom.try_recv()) is not None:
            started = True
            over = over or o.payload.to_bytes() == END
        if over:
            token.undeclare()
            return f"steps {steps} misses {misses} heard {heard}"
        if started:
            step()
            steps += 1
        release += period
        now = time.monotonic()
        if now > release:  # the same deadline rule as zflock's robot
            missed = int((now - release) // period) + 1
            misses += missed if started else 0
            release += (missed - 1) * period


def record(session: zenoh.Session, args: argparse.Namespace) -> str:
    sub = session.declare_subscriber(keys.everything(args.run), zenoh.handlers.FifoChannel(1 << 20))
    token = session.liveliness().declare_token(keys.alive_node(args.run, "recorder"))  # held while recording
    status, count = keys.status(args.run), 0
    while True:
        s = sub.recv()
        count += 1
        if str(s.key_expr) == status:
            token.undeclare()
            return f"recorded {count}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m zflock.tools.bench.skeleton")
    ap.add_argument("node", choices=("world", "agent", "record"))
    ap.add_argument("--run", required=True)
    ap.add_argument("-e", "--connect", required=True)
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--robots", type=int, default=0)
    ap.add_argument("--ticks", type=int, default=0)
    ap.add_argument("--hz", type=float, default=50.0, help="realtime: world steps or robot control steps per second")
    ap.add_argument("--odom-every", type=int, default=1, help="realtime: world ticks per odometry")
    ap.add_argument("--id", type=int, default=0)
    ap.add_argument("--x", type=float, default=0.0)
    ap.add_argument("--y", type=float, default=0.0)
    ap.add_argument("--cell", type=float, default=4.0)
    ap.add_argument("--radius", type=float, default=10.0)
    args = ap.parse_args(argv)
    with zenoh.open(client_config(args.connect)) as session:
        print({"world": world, "agent": agent, "record": record}[args.node](session, args), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())


# --------------------------------------------------------------------------- the benchmark's side


def run(scn, folder, *, timeout_s: float = 1800.0) -> dict:
    """One skeleton run of ``scn``'s robots (at their start positions), mode and length.

    Returns ticks, wall_s (the world's tick loop), per-kind CPU seconds from the world's start,
    and the robots' control steps and deadline misses.
    """
    import os
    import signal
    import subprocess

    from zflock.layouts import initial_state
    from zflock.tools.launcher import ROBOT_NICE, Launch, start_router
    from zflock.world.realtime import odometry_every

    launch = Launch(folder)
    procs: dict[str, subprocess.Popen] = {}
    rt = scn.runtime
    realtime = rt.mode == "realtime"
    ticks = round(scn.timing.duration * rt.world_hz) if realtime else scn.ticks
    st = initial_state(scn)

    def start(name: str, argv: list[str], nice: int = 0) -> None:
        log = open(launch.logs / f"{name}.log", "wb")
        procs[name] = subprocess.Popen(
            [sys.executable, "-m", "zflock.tools.bench.skeleton", *argv], stdout=log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=(lambda: os.nice(nice)) if nice else None,  # noqa: PLW1509
        )

    try:
        _router, ep = start_router(launch)
        common = ["--run", "skeleton", "-e", ep, "--mode", rt.mode]
        start("recorder", ["record", *common])
        for i in range(scn.robots):
            # --x=V: argparse takes "-4.9e-16" after a bare --x for an option
            start(f"robot{i}", ["agent", *common, "--id", str(i), f"--x={float(st.x[i])!r}", f"--y={float(st.y[i])!r}",
                                "--cell", repr(rt.cell_size), "--radius", repr(scn.params.R + rt.subscribe_margin),
                                "--hz", repr(rt.control_hz * rt.time_scale)], nice=ROBOT_NICE)
        start("world", ["world", *common, "--robots", str(scn.robots), "--ticks", str(ticks), "--hz", repr(rt.world_hz * rt.time_scale),
                        "--odom-every", str(odometry_every(rt.world_hz, rt.control_hz))])
        cpu0 = cpu = None
        deadline = time.monotonic() + timeout_s
        while procs["world"].poll() is None and time.monotonic() < deadline:
            now = {k: _cpu_s(p.pid) for k, p in procs.items()} | {"router": _cpu_s(_router.proc.pid)}
            cpu = {k: v for k, v in now.items() if v is not None}
            if cpu0 is None and "start: " in (launch.logs / "world.log").read_text(errors="replace"):
                cpu0 = dict(cpu)
            time.sleep(0.2)
        for p in procs.values():
            try:
                p.wait(max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        launch.stop(launch.children)
    return _summary(launch.logs, scn.robots, {k: v - (cpu0 or {}).get(k, 0.0) for k, v in (cpu or {}).items()})


def _cpu_s(pid: int) -> float | None:
    import os
    from pathlib import Path

    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _summary(logs, robots: int, cpu: dict[str, float]) -> dict:
    """The world's tick loop and the robots' step counts from the nodes' last lines."""
    last = {f.stem: (f.read_text(errors="replace").strip().splitlines() or [""])[-1] for f in logs.glob("*.log")}
    world = last.get("world", "")
    ticks, wall = (int(world.split()[1]), float(world.split()[4])) if world.startswith("done: ") else (0, float("nan"))
    steps = misses = 0
    for name, line in last.items():
        if name.startswith("robot") and line.startswith("steps "):
            w = line.split()
            steps, misses = steps + int(w[1]), misses + int(w[3])
    by_kind = {"robot (each)": sum(v for k, v in cpu.items() if k.startswith("robot")) / max(robots, 1)}
    by_kind.update({k: v for k, v in cpu.items() if not k.startswith("robot")})
    return {"ticks": ticks, "wall_s": wall, "steps": steps, "misses": misses, "cpu": by_kind, "cpu_total": sum(cpu.values())}
