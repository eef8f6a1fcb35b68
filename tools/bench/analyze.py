"""Benchmark of the recording and of ``zflock analyze``: ``python -m zflock.tools.bench.analyze``.

Prints one table: analysing an N-robot run (default 15 robots, 150 s at dt = 0.01; target <= 2 s
wall), recorder throughput through ``Recorder.write`` (target >= 50,000 messages/s) and bytes per
robot-tick on disk. The run is a real ``world.sim.simulate`` recording.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import msgspec

from zflock import keys, protocol, recording
from zflock.config import Timing, load_scenario
from zflock.tools.analysis import analyze
from zflock.world.sim import simulate

RUN = "bench"


def _messages(run: str, n: int, ticks: int) -> list[tuple[str, protocol.Message]]:
    """A run's worth of odometry, commands (with neighbour lists) and graphs, as the runtime sends them."""
    out: list[tuple[str, protocol.Message]] = []
    nbs = list(range(n))
    for k in range(ticks):
        t_ns = round(k * 0.01 * 1e9)
        for i in range(n):
            out.append((keys.odom(run, i), protocol.Odometry(run=run, tick=k, t_ns=t_ns, id=i, x=0.1 * i, y=0.01 * k, theta=1.57, v=0.5, w=0.01)))
        for i in range(n):
            others = nbs[:i] + nbs[i + 1 :]
            cmd = protocol.Command(
                run=run, tick=k, t_ns=t_ns, id=i, u=0.1, tau=-0.2, neighbours=others, neighbour_ticks=[max(k - 1, 0)] * (n - 1), seq=k
            )
            out.append((keys.cmd(run, i), cmd))
        src, dst = [i for i in nbs for _ in range(n - 1)], [j for i in nbs for j in nbs if j != i]
        out.append((keys.graph(run), protocol.Graph(run=run, tick=k, t_ns=t_ns, src=src, dst=dst)))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m zflock.tools.bench.analyze", description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=15)
    p.add_argument("--duration", type=float, default=150.0, help="simulated seconds at dt = 0.01")
    p.add_argument("--repeat", type=int, default=3, help="analyse this many times, report the best")
    args = p.parse_args(argv)

    scn = load_scenario("paper-free", robots=args.robots)
    scn = msgspec.structs.replace(scn, timing=Timing(dt=0.01, duration=args.duration))
    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        t0 = time.perf_counter()
        with recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "sim")) as rec:
            res = simulate(scn, recorder=rec, run=RUN)
        sim_wall = time.perf_counter() - t0
        written = sum(rec.counts.values())
        size = path.stat().st_size

        walls, cpus = [], []
        for _ in range(args.repeat):
            w0, c0 = time.perf_counter(), time.process_time()
            a = analyze(path)
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
        same = a.goals == res.goals
        rows.append((f"analyze {scn.robots} robots, {args.duration:g} s, dt 0.01 ({scn.ticks} ticks, {written} msgs)",
                     f"{min(walls):.2f} s wall ({min(cpus):.2f} s CPU)", "<= 2 s"))
        rows.append(("analyze goals == in-memory sim goals", str(same), "True"))
        rows.append(("simulate + record (for reference)", f"{sim_wall:.2f} s", ""))
        rows.append(("bytes on disk per robot-tick", f"{size / (scn.ticks * scn.robots):.1f} B ({size / 1e6:.1f} MB)", ""))

        msgs = _messages(RUN, scn.robots, 2000)
        tpath = Path(tmp) / "throughput.mcap"
        rec = recording.Recorder(tpath, recording.RunInfo.for_scenario(scn, RUN, "realtime"))
        w0, c0 = time.perf_counter(), time.process_time()
        for key, m in msgs:
            rec.write(key, m)
        rec.close()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        rows.append((f"Recorder.write throughput ({len(msgs)} msgs, odom/cmd/graph mix, incl. close)",
                     f"{len(msgs) / wall:,.0f} msg/s wall ({len(msgs) / cpu:,.0f} per CPU s)", ">= 50,000"))
        rows.append(("recorder chunks: messages per chunk (avg)", f"{len(msgs) / max(_chunks(tpath), 1):.0f}", ""))

    width = max(len(r[0]) for r in rows)
    vwidth = max(len(r[1]) for r in rows)
    print(f"{'measure':<{width}}  {'result':<{vwidth}}  target")
    for name, value, target in rows:
        print(f"{name:<{width}}  {value:<{vwidth}}  {target}")
    print(f"(cores: {os.cpu_count()}, load average {os.getloadavg()[0]:.1f})")
    return 0


def _chunks(path: Path) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary().statistics.chunk_count


if __name__ == "__main__":
    raise SystemExit(main())
