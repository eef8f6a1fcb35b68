"""``zflock analyze RUN.mcap``: goals, communication statistics and plots of a run from its recording alone.

The command only; the analysis is ``zflock.tools.analysis`` (its names are imported here so
``from zflock.tools.analyze import analyze`` and ``analyze.report(a)`` keep working).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec

from zflock.tools.analysis import Analysis, analyze, compare_table, deltas, report, seq_gaps

__all__ = ["Analysis", "add_arguments", "analyze", "compare_table", "deltas", "report", "run", "seq_gaps"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", nargs="?", metavar="RUN.mcap", help="the recording to analyse")
    p.add_argument("--json", action="store_true", help="print the goals (top level), recording, comm and health as JSON")
    p.add_argument("--plots", metavar="DIR", type=Path, help="write the paper's figures (PNG) and an animation (GIF) here")
    p.add_argument("--compare", nargs=2, metavar=("A.mcap", "B.mcap"), type=Path, help="two runs side by side: goals and deltas")


def run(args: argparse.Namespace) -> int:
    if (args.recording is None) == (args.compare is None):
        print("zflock analyze: error: give one RUN.mcap or --compare A.mcap B.mcap", file=sys.stderr)
        return 2
    progress = not args.json and sys.stderr.isatty()
    if args.compare:
        a, b = (analyze(p, progress=progress) for p in args.compare)
        if args.json:
            print(msgspec.json.encode({"a": a.as_json(), "b": b.as_json(), "delta": deltas(a.goals, b.goals)}).decode())
        else:
            print(compare_table(a, b))
        if args.plots:
            from zflock.tools.analysis import plots

            written = plots.compare_plots(a, b, args.plots)
            if not args.json:
                print(f"plots: {len(written)} files in {args.plots}")
        return 0
    a = analyze(args.recording, progress=progress)
    if args.json:
        print(msgspec.json.encode(a.as_json()).decode())
    else:
        print(report(a))
    if args.plots:
        from zflock.tools.analysis import plots

        written = plots.write_plots(a, args.plots, progress=progress)
        if not args.json:
            print(f"plots: {len(written)} files in {args.plots}")
    return 0
