"""``python -m zflock.tools.bench.runtime``: the distributed runtime's speed and memory, one table.

1. Floor: raw Zenoh ping-pong (100 B) between two client sessions through the run's router
   (after the run, on the same router).
   A lockstep tick needs at least one world -> robot -> world round trip, so 1/RTT ticks/s.
2. Lockstep paper-free, 15 robot processes, 100 s at dt = 0.01 (10,000 ticks), with recorder:
   ticks/s wall from the world's status stamps; CPU per tick by process kind (/proc/<pid>/stat).
3. Realtime, 50 robot processes (the random layout) at control_hz = 50: control deadlines met.
4. Memory per robot process (RSS and PSS from /proc/<pid>/smaps_rollup, sampled mid-run), and
   state messages received per robot per tick against its neighbour count (from the recording).
5. ``skeleton``: the same lockstep run through a law-free skeleton of the same shape
   (``bench.skeleton``), every figure as zflock / skeleton; ``capacity``: the largest flock
   meeting >= 99 % of control deadlines at 50 and 20 Hz, zflock and skeleton (``bench.capacity``).
6. ``secure``: the cost of ``--secure`` (TLS, user/password, the router's access control): the
   lockstep run of part 2 plain and secured, alternated ``--secure-repeat`` times in this one run,
   ticks/s and CPU per tick side by side (a deployment made by ``zflock secure init`` in the
   benchmark's folder; every node gets ``--secure DIR`` as ``zflock run --secure`` gives it).

Everything runs through the same node programs and launcher process management as ``zflock run``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import msgspec
import numpy as np

from zflock import keys, protocol
from zflock.config import Scenario, Timing, load_scenario, to_toml
from zflock.recording import open_recording
from zflock.tools.analysis import seq_gaps
from zflock.tools.bench import capacity
from zflock.tools.launcher import Launch, client_config, start_router
from zflock.zenoh_cli import open_session

CLK = os.sysconf("SC_CLK_TCK")


def ping_pong(endpoint: str, rounds: int = 2000, size: int = 100) -> list[float]:
    """Round-trip times [s] of ``size``-byte messages between two clients via the router."""
    import zenoh

    with open_session(client_config(endpoint)) as a, open_session(client_config(endpoint)) as b:
        ping = a.declare_publisher("zflock-bench/ping", congestion_control=zenoh.CongestionControl.BLOCK)
        pong = b.declare_publisher("zflock-bench/pong", congestion_control=zenoh.CongestionControl.BLOCK)
        b_in = b.declare_subscriber("zflock-bench/ping", zenoh.handlers.FifoChannel(4096))
        a_in = a.declare_subscriber("zflock-bench/pong", zenoh.handlers.FifoChannel(4096))
        payload = bytes(size)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # until both subscriptions are routed
            ping.put(payload)
            pong.put(payload)
            if _recv_for(b_in, 0.05) is not None and _recv_for(a_in, 0.05) is not None:
                break
        time.sleep(0.1)  # let the warm-up's last samples land, then drop them
        while b_in.try_recv() is not None or a_in.try_recv() is not None:
            pass
        rtts = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            ping.put(payload)
            b_in.recv()
            pong.put(payload)
            a_in.recv()
            rtts.append(time.perf_counter() - t0)
        return rtts


def _recv_for(sub, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return s
        time.sleep(0.001)
    return None


def _cpu_s(pid: int) -> float | None:
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(f[11]) + int(f[12])) / CLK


def _memory_kb(pid: int) -> tuple[int, int] | None:
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    vals = {line.split(":")[0]: int(line.split()[1]) for line in text.splitlines()[1:] if line.endswith("kB")}
    return vals.get("Rss", 0), vals.get("Pss", 0)


def distributed(scn: Scenario, folder: Path, *, recorder: bool = True, timeout_s: float = 3600, secure: Path | None = None) -> dict:
    """One run through router, (recorder,) world and robot processes; measurements while it runs.

    ``secure``: a deployment of ``zflock secure init``, given to every node as ``zflock run`` does
    (no ping-pong then: no credential may put on the benchmark's keys).
    """
    launch = Launch(folder)
    path = folder / "scenario.toml"
    path.write_text(to_toml(scn))
    run = "bench"
    mcap = folder / "run.mcap"
    flags = [] if secure is None else ["--secure", str(secure.resolve())]
    rtts: list[float] = []
    try:
        _router, endpoint = start_router(launch, secure=flags)
        common = [str(path), "--run", run, "-e", endpoint, *flags]
        if recorder:
            launch.start("recorder", ["record", *common, "--out", str(mcap)])
        robots = [launch.start(f"robot{i}", ["agent", *common, "--id", str(i)], robot=True) for i in range(scn.robots)]
        world = launch.start("world", ["world", *common] + ([] if recorder else ["--no-recorder"]))
        cpu: dict[str, float] = {}
        cpu0: dict[str, float] | None = None  # at the world's start: process start-up is not the run's cost
        mem: list[tuple[int, int]] = []
        started = time.monotonic()
        while world.alive() and time.monotonic() - started < timeout_s:
            for c in launch.children:
                v = _cpu_s(c.proc.pid)
                if v is not None:
                    cpu[c.name] = v
            if cpu0 is None and "start: " in world.log.read_text(errors="replace"):
                cpu0, started = dict(cpu), time.monotonic()
            if cpu0 is not None and not mem and time.monotonic() - started > 3:  # mid-run: every robot has its session and cells
                mem = [m for m in (_memory_kb(r.proc.pid) for r in robots) if m]
            time.sleep(0.2)
        cpu = {k: v - (cpu0 or {}).get(k, 0.0) for k, v in cpu.items()}
        elapsed = time.monotonic() - started
        launch.wait([c for c in launch.children if c.name == "recorder"], 60)
        launch.wait(robots, 10)
        # After the run, through its router, in a spawned process: this one starts children with
        # preexec_fn, so it must never hold Zenoh's threads.
        if secure is None:
            with multiprocessing.get_context("spawn").Pool(1) as pool:
                rtts = pool.apply(ping_pong, (endpoint,))
    finally:
        launch.stop([c for c in launch.children if c.name != "router"])
        launch.stop([c for c in launch.children if c.name == "router"])
    ticks, wall = _world_wall(folder / "logs" / "world.log")
    out = {"rtt": rtts, "cpu": cpu, "mem": mem, "ticks": ticks, "wall_s": wall, "elapsed_s": elapsed}
    if recorder:
        out.update(_from_recording(mcap))
    return out


def _world_wall(log: Path) -> tuple[int, float]:
    """(ticks, wall s) of the tick loop from the world's 'done: N ticks in S s wall' line."""
    for line in log.read_text(errors="replace").splitlines():
        if "done: " in line and " s wall" in line:
            head = line.split("done: ")[1]
            return int(head.split(" ticks in ")[0]), float(head.split(" ticks in ")[1].split(" s wall")[0])
    return 0, float("nan")


def _from_recording(mcap: Path) -> dict:
    rec = open_recording(mcap)
    dec = protocol.decoder()
    rx_per_tick: dict[int, list[int]] = {}
    nb_per_tick: dict[int, list[int]] = {}
    health: dict[str, dict[str, int]] = {}
    cmd_ids: list[int] = []
    cmd_seqs: list[int] = []
    for _topic, payload, _lt, _pt in rec.messages([keys.channel(keys.rx(rec.info.run, 0)), keys.channel(keys.cmd(rec.info.run, 0)),
                                                   keys.channel(keys.health(rec.info.run, "x"))]):
        m = dec.decode(payload)
        if isinstance(m, protocol.RxLog):  # an older robot's
            rx_per_tick.setdefault(m.id, []).append(len(m.senders))
        elif isinstance(m, protocol.Command):
            rx_per_tick.setdefault(m.id, []).append(len(m.rx_senders))
            nb_per_tick.setdefault(m.id, []).append(len(m.neighbours))
            cmd_ids.append(m.id)
            cmd_seqs.append(m.seq)
        elif isinstance(m, protocol.Health):
            health[m.node] = m.counters
    return {
        "rx": [float(np.mean(v)) for _i, v in sorted(rx_per_tick.items())],
        "nb": [float(np.mean(v)) for _i, v in sorted(nb_per_tick.items())],
        "health": health,
        "commands": len(cmd_ids),
        "commands_missing": seq_gaps(np.array(cmd_ids, np.int64), np.array(cmd_seqs, np.int64)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m zflock.tools.bench.runtime", description=__doc__.split("\n")[0])
    ap.add_argument("--lockstep-duration", type=float, default=100.0, help="simulated s of the lockstep run (default 100: 10,000 ticks)")
    ap.add_argument("--lever-duration", type=float, default=20.0, help="simulated s of each lever run (default 20)")
    ap.add_argument("--realtime-robots", type=int, default=50)
    ap.add_argument("--realtime-duration", type=float, default=20.0)
    ap.add_argument("--capacity-duration", type=float, default=10.0, help="simulated s of each capacity run (default 10)")
    ap.add_argument("--secure-repeat", type=int, default=2, metavar="K", help="plain/--secure pairs of the secure part, alternated (default 2)")
    ap.add_argument("--parts", type=_parts, default=PARTS, metavar="P,P",
                    help=f"comma-separated parts to run, of {','.join(PARTS)} (default all)")
    args = ap.parse_args(argv)
    base = Path(tempfile.mkdtemp(prefix="zflock-bench-"))
    load0 = os.getloadavg()[0]
    rows: list[tuple[str, str, str]] = []

    free = load_scenario("paper-free")
    free = msgspec.structs.replace(free, timing=Timing(dt=free.timing.dt, duration=args.lockstep_duration))
    zflock_lockstep = None
    if "lockstep" in args.parts:
        lockstep_rows, zflock_lockstep = _lockstep(free, base)
        rows += lockstep_rows
    if "skeleton" in args.parts:
        rows += capacity.skeleton_rows(free, base, zflock_lockstep)
    if "levers" in args.parts:
        rows += _levers(free, base, args.lever_duration)
    if "realtime" in args.parts:
        rows += _realtime(base, args.realtime_robots, args.realtime_duration)
    if "capacity" in args.parts:
        rows += capacity.capacity_rows(base, (50.0, 20.0), args.capacity_duration)
    if "secure" in args.parts:
        rows += _secure(free, base, args.secure_repeat)

    w = [max(len(r[i]) for r in rows) for i in range(3)]
    print(f"zflock runtime benchmark ({os.cpu_count()} cores, load before start {load0:.2f}); runs in {base}")
    for r in rows:
        print(f"  {r[0]:<{w[0]}}  {r[1]:<{w[1]}}  {r[2]}")
    return 0


PARTS = ("lockstep", "skeleton", "levers", "realtime", "capacity", "secure")


def _parts(text: str) -> tuple[str, ...]:
    parts = tuple(p.strip() for p in text.split(",") if p.strip())
    bad = [p for p in parts if p not in PARTS]
    if bad or not parts:
        raise argparse.ArgumentTypeError(f"unknown part(s) {bad or text!r}; choose from {', '.join(PARTS)}")
    return parts


def _lockstep(free: Scenario, base: Path) -> tuple[list[tuple[str, str, str]], dict]:
    rows: list[tuple[str, str, str]] = []
    print(f"lockstep: paper-free, {free.robots} robots, {free.ticks} ticks ...", file=sys.stderr)
    ls = distributed(free, base / "lockstep")
    rtt = np.array(ls["rtt"]) * 1e6
    floor = 1e6 / statistics.median(rtt)
    tps = ls["ticks"] / ls["wall_s"]
    rows += [
        ("Zenoh ping-pong via router, 100 B", f"median {np.median(rtt):.0f} us, p99 {np.percentile(rtt, 99):.0f} us", f"floor {floor:.0f} ticks/s"),
        (f"lockstep paper-free, {free.robots} robots, {ls['ticks']} ticks", f"{ls['wall_s']:.1f} s wall", f"{tps:.0f} ticks/s (target >= 500)"),
    ]
    ticks = max(ls["ticks"], 1)
    total = sum(ls["cpu"].values())
    rows.append(("  CPU per tick, all processes", f"{total / ticks * 1e6:.0f} us", f"{total / ls['elapsed_s']:.2f} cores busy (world start to end)"))
    for kind, cpu_s in _cpu_by_kind(ls["cpu"], free.robots).items():
        rows.append((f"  CPU per tick, {kind}", f"{cpu_s / ticks * 1e6:.0f} us", ""))
    rx, nb = np.array(ls["rx"]), np.array(ls["nb"])
    rows.append(("  states received per robot per tick", f"mean {rx.mean():.1f} (min {rx.min():.1f}, max {rx.max():.1f})",
                 f"neighbours used {nb.mean():.1f}; {rx.sum() / max(nb.sum(), 1e-9):.2f}x"))
    if ls["mem"]:
        rss = np.array([m[0] for m in ls["mem"]]) / 1024
        pss = np.array([m[1] for m in ls["mem"]]) / 1024
        rows.append(("memory per robot process", f"RSS {rss.mean():.1f} MB (max {rss.max():.1f})", f"PSS {pss.mean():.1f} MB (max {pss.max():.1f})"))
    return rows, ls


def _cpu_by_kind(cpu: dict[str, float], robots: int) -> dict[str, float]:
    """CPU seconds by process kind; robots as the mean of one robot process."""
    by_kind = {"robot (each)": 0.0, "world": 0.0, "router": 0.0, "recorder": 0.0}
    for name, s in cpu.items():
        kind = "robot (each)" if name.startswith("robot") else name
        by_kind[kind] = by_kind.get(kind, 0.0) + s
    by_kind["robot (each)"] /= max(robots, 1)
    return by_kind


def _levers(free: Scenario, base: Path, duration: float) -> list[tuple[str, str, str]]:
    rows: list[tuple[str, str, str]] = []
    # Levers, each a shorter lockstep paper-free run: cell size / margin (deliveries vs
    # re-subscriptions) and the recorder's share.
    for label, cell, margin, rec in (("cells 2 m, margin 1 m", 2.0, 1.0, True), ("cells 4 m, margin 2 m", 4.0, 2.0, True),
                                     ("default cells, no recorder", None, None, False)):
        rt_ = msgspec.structs.replace(free.runtime, cell_size=cell or free.runtime.cell_size, subscribe_margin=margin or free.runtime.subscribe_margin)
        v = msgspec.structs.replace(free, runtime=rt_, timing=Timing(dt=free.timing.dt, duration=duration))
        print(f"lever: {label} ...", file=sys.stderr)
        r = distributed(v, base / label.replace(" ", "_").replace(",", ""), recorder=rec)
        cpu = sum(r["cpu"].values()) / max(r["ticks"], 1) * 1e6
        rx_txt = f"states rx/robot/tick {np.mean(r['rx']):.1f}" if rec else ""
        rows.append((f"  lever: {label}, {r['ticks']} ticks", f"{r['ticks'] / r['wall_s']:.0f} ticks/s, {cpu:.0f} us CPU/tick", rx_txt))
    return rows


def _secure(free: Scenario, base: Path, repeat: int) -> list[tuple[str, str, str]]:
    """The lockstep run plain and with ``--secure``, alternated so drifting load hits both alike."""
    from zflock.tools.secure_cmd import init  # cryptography: only for this part

    creds = base / "secure-deployment"
    init(creds, free.robots, [])
    rows: list[tuple[str, str, str]] = []
    ratios = []
    for k in range(max(repeat, 1)):
        got = {}
        for label, sec in (("plain", None), ("secure", creds)):
            print(f"secure: paper-free, {free.robots} robots, {free.ticks} ticks, {label} ({k + 1}/{repeat}) ...", file=sys.stderr)
            r = distributed(free, base / f"secure-{k}-{label}", secure=sec)
            ticks = max(r["ticks"], 1)
            got[label] = (r["ticks"] / r["wall_s"], sum(r["cpu"].values()) / ticks * 1e6, r["cpu"].get("router", 0.0) / ticks * 1e6)
        (p_tps, p_cpu, p_router), (s_tps, s_cpu, s_router) = got["plain"], got["secure"]
        ratios.append(s_tps / p_tps)
        rows.append((f"lockstep paper-free, {free.robots} robots, {free.ticks} ticks, pair {k + 1}",
                     f"plain {p_tps:.0f} ticks/s, {p_cpu:.0f} us CPU/tick (router {p_router:.0f})",
                     f"--secure {s_tps:.0f} ticks/s, {s_cpu:.0f} us CPU/tick (router {s_router:.0f})"))
    rows.append(("  --secure / plain ticks/s", f"median {statistics.median(ratios):.2f}x", f"pairs {', '.join(f'{x:.2f}' for x in ratios)}"))
    return rows


def _realtime(base: Path, robots: int, duration: float) -> list[tuple[str, str, str]]:
    rows: list[tuple[str, str, str]] = []
    rt_scn = load_scenario("random", robots=robots)
    rt_scn = msgspec.structs.replace(
        rt_scn, timing=Timing(dt=rt_scn.timing.dt, duration=duration),
        runtime=msgspec.structs.replace(rt_scn.runtime, mode="realtime"),
    )
    print(f"realtime: random, {rt_scn.robots} robots at {rt_scn.runtime.control_hz:g} Hz, {duration:g} s ...", file=sys.stderr)
    rt = distributed(rt_scn, base / "realtime")
    steps = sum(c.get("control_steps", 0) for n, c in rt["health"].items() if n.startswith("robot"))
    misses = sum(c.get("deadline_misses", 0) for n, c in rt["health"].items() if n.startswith("robot"))
    met = steps / (steps + misses) if steps + misses else float("nan")
    rx, nb = np.array(rt["rx"]), np.array(rt["nb"])
    total = sum(rt["cpu"].values())
    rows += [
        (f"realtime random, {rt_scn.robots} robots at {rt_scn.runtime.control_hz:g} Hz", f"{steps} control steps, {misses} missed",
         f"{met * 100:.2f} % deadlines met (target >= 99 %)"),
        ("  CPU, all processes", f"{total / rt['elapsed_s']:.2f} cores busy (world start to end)", ""),
        *((f"  CPU per control step, {kind}", f"{cpu_s / max(steps, 1) * 1e6 * (rt_scn.robots if kind.startswith('robot') else 1):.0f} us", "")
          for kind, cpu_s in _cpu_by_kind(rt["cpu"], rt_scn.robots).items()),
        ("  states received per robot per step", f"mean {rx.mean():.1f} (max {rx.max():.1f})", f"neighbours used {nb.mean():.1f}"),
        ("  commands missing from the recording", f"{rt['commands_missing']} of {rt['commands'] + rt['commands_missing']}", "realtime DROPs under congestion"),
    ]
    if rt["mem"]:
        rss = np.array([m[0] for m in rt["mem"]]) / 1024
        pss = np.array([m[1] for m in rt["mem"]]) / 1024
        rows.append(("  memory per robot process", f"RSS {rss.mean():.1f} MB", f"PSS {pss.mean():.1f} MB"))
    return rows


if __name__ == "__main__":
    sys.exit(main())
