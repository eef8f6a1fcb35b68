"""``zflock analyze RUN.mcap``: goals, communication statistics and plots of a run from its recording alone.

A run recorded in several files (a restarted recorder writes ``run.part2.mcap`` beside
``run.mcap``) is analysed as one: give its files or its folder (``recording.parts``).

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
    p.add_argument("recording", nargs="*", metavar="RUN.mcap", type=Path,
                   help="the recording to analyse: a file, the files of one run, or the run's folder (all its parts)")
    p.add_argument("--json", action="store_true", help="print the goals (top level), recording, comm and health as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="one health line per robot (default: robots folded into one line)")
    p.add_argument("--plots", metavar="DIR", type=Path, help="write the paper's figures (PNG) and an animation (GIF) here")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), type=Path, help="two runs (files or run folders) side by side: goals and deltas")


def run(args: argparse.Namespace) -> int:
    if bool(args.recording) == (args.compare is not None):
        print("zflock analyze: error: give one RUN.mcap (or the files or folder of one run) or --compare A B", file=sys.stderr)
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
    a = analyze(args.recording[0] if len(args.recording) == 1 else args.recording, progress=progress)
    if args.json:
        print(msgspec.json.encode(a.as_json()).decode())
    else:
        print(report(a, verbose=args.verbose))
    if args.plots:
        from zflock.tools.analysis import plots

        written = plots.write_plots(a, args.plots, progress=progress)
        if not args.json:
            print(f"plots: {len(written)} files in {args.plots}")
    return 0
