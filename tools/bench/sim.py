"""Benchmark of ``zflock sim``: steps/s for 100, 1,000 and 10,000 random robots (no recording) and
for the paper's 15 robots with and without recording. Run: ``python -m zflock.tools.bench.sim``.

Only the tick loop is timed (``SimResult.wall_s``), not the layout or the precondition check.
Large random flocks violate the theorem's precondition; that is expected here and only noted.
"""

from __future__ import annotations

import contextlib
import io
import os
import platform
import tempfile
from pathlib import Path

import msgspec
import numpy as np
from mcap.reader import make_reader

from zflock.config import Scenario, Timing, load_scenario
from zflock.recording import Recorder, RunInfo
from zflock.world.sim import SimResult, simulate

DT = 0.01
RANDOM_RUNS = ((100, 2000), (1_000, 1000), (10_000, 300))  # (robots, ticks)
RECORDED_TICKS = 10_000  # the paper's 100 s study


def _with_ticks(scn: Scenario, ticks: int) -> Scenario:
    return msgspec.structs.replace(scn, timing=Timing(dt=DT, duration=ticks * DT))


def _run(scn: Scenario, recording: Path | None = None) -> SimResult:
    with contextlib.redirect_stderr(io.StringIO()):  # the expected precondition warnings
        if recording is None:
            return simulate(scn)
        with Recorder(recording, RunInfo.for_scenario(scn, "bench", "sim")) as rec:
            return simulate(scn, recorder=rec, run="bench")


def main() -> int:
    print(f"zflock sim benchmark: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, numpy {np.__version__}, dt = {DT} s")
    head = f"{'case':<28} {'robots':>7} {'ticks':>6} {'wall s':>8} {'steps/s':>9} {'robot-steps/s':>14} {'x real time':>12} {'rebuilds':>9} {'precond':>8}"
    print(head)
    print("-" * len(head))

    def row(case: str, res: SimResult, extra: str = "") -> None:
        g = res.goals
        rtf = res.steps_per_s * DT
        print(
            f"{case:<28} {g.robots:>7,} {g.ticks:>6,} {res.wall_s:>8.2f} {res.steps_per_s:>9,.0f} "
            f"{res.steps_per_s * g.robots:>14,.0f} {rtf:>12.2f} {res.rebuilds:>9} {'ok' if g.precondition_ok else 'violated':>8}{extra}"
        )

    for robots, ticks in RANDOM_RUNS:
        row("random, no recording", _run(_with_ticks(load_scenario("random", robots=robots, seed=0), ticks)))
    paper = _with_ticks(load_scenario("paper-free", seed=1), RECORDED_TICKS)
    row("paper-free, no recording", _run(paper))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "run.mcap"
        res = _run(paper, path)
        with open(path, "rb") as f:
            msgs = make_reader(f).get_summary().statistics.message_count
        row("paper-free, recording", res, f"   {msgs:,} messages, {path.stat().st_size / 1e6:.1f} MB, {msgs / res.wall_s:,.0f} msg/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
