"""``zflock sim SCENARIO``: run a whole flock in this process (vectorised), record it, print the goals.

The recording (default ``runs/<scenario>-sim-<date>-<time>-<random>/run.mcap``) has the odom, beta, cmd,
graph and status channels a distributed run has, so ``zflock analyze`` reads both alike.
``--json`` prints one JSON object on stdout: the Goals keys at top level, plus ``precondition``,
``recording`` (null with ``--no-record``; else path, run, mode, scenario and seed, named as in
``zflock analyze --json``), ``scenario``, ``seed``, ``wall_s``, ``steps_per_s`` and ``interrupted``.

A start with a pair closer than r0 is outside the theorem and refused (exit 2, the pair named)
unless ``--force``. Ctrl-C (SIGINT) or SIGTERM stops the run after the tick under way: the goals
of the ticks simulated so far are printed, said to be partial, the recording ends "aborted", and
the exit status is 130.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec

from zflock import config, keys
from zflock.errors import ScenarioError
from zflock.layouts import initial_state
from zflock.nodes.runner import StopSignals
from zflock.recording import Recorder, RunInfo
from zflock.tools.cli import emit
from zflock.world import goals as metrics
from zflock.world.goals import check_precondition, start_refusal
from zflock.world.sim import simulate


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help=f"built-in name ({', '.join(config.builtin_names())}) or a TOML file")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--robots", type=int, help="override the number of robots (not for explicit layouts)")
    p.add_argument("--duration", type=float, metavar="SECONDS", help="override the simulated duration")
    p.add_argument("--fault", action="append", default=[], metavar="KEY=VALUE",
                   help="a [faults] setting (repeatable), e.g. loss=0.3: the radio modelled as the robots have it (= lockstep)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR", help="a fresh run folder DIR/<run id>/ gets run.mcap (default runs/)")
    out.add_argument("--no-record", action="store_true", help="do not write a recording")
    p.add_argument("--json", action="store_true", help="print one JSON object (goals and precondition) on stdout, nothing else")
    p.add_argument("--quiet", action="store_true", help="no progress bar (there is none unless stderr is a terminal)")
    p.add_argument("--force", action="store_true", help="run a start outside the theorem that is refused otherwise (a pair closer than r0)")


def run(args: argparse.Namespace) -> int:
    scn = config.with_faults(config.load_scenario(args.scenario, seed=args.seed, robots=args.robots, duration=args.duration), args.fault)
    refusal = start_refusal(check_precondition(scn, initial_state(scn)))
    if refusal and not args.force:
        raise ScenarioError(refusal)
    run_id = keys.new_run_id(f"{scn.name}-sim")
    path: Path | None = None
    if not args.no_record:
        folder = args.out / run_id
        try:
            folder.mkdir(parents=True)
        except OSError as exc:
            raise ScenarioError(f"cannot create the run folder {folder}: {exc}") from exc
        path = folder / "run.mcap"
    progress = not (args.quiet or args.json) and sys.stderr.isatty()  # a bar in a log file is noise
    stop = StopSignals()  # Ctrl-C ends the run between two ticks: the recording stays whole
    if path is None:
        result = simulate(scn, run=run_id, progress=progress, stop=lambda: stop.requested)
    else:
        with Recorder(path, RunInfo.for_scenario(scn, run_id, "sim")) as rec:
            result = simulate(scn, recorder=rec, run=run_id, progress=progress, stop=lambda: stop.requested)
    goals = result.goals
    code = 130 if result.interrupted else 0
    if args.json:
        doc = msgspec.to_builtins(goals)
        doc.update(
            precondition=msgspec.to_builtins(result.precondition),
            # The keys of ``zflock analyze --json``'s recording object that a sim knows at its end.
            recording=None if path is None else {"path": str(path), "run": run_id, "mode": "sim", "scenario": scn.name, "seed": scn.seed},
            scenario=scn.name,
            seed=scn.seed,
            wall_s=result.wall_s,
            steps_per_s=result.steps_per_s,
            interrupted=result.interrupted,
        )
        emit(msgspec.json.encode(doc).decode())
        return code
    lines = [metrics.goals_table(goals, title=f"{scn.name} (seed {scn.seed})"),
             f"simulated {goals.ticks} ticks in {result.wall_s:.2f} s ({result.steps_per_s:,.0f} steps/s)"]
    if result.interrupted:
        lines.append(f"interrupted after {goals.ticks} of {scn.ticks} ticks: the goals are those of the ticks simulated")
    if path is not None:
        lines.append(f"recorded to {path}")
    emit("\n".join(lines))
    return code
