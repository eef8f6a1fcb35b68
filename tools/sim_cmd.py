"""``zflock sim SCENARIO``: run a whole flock in this process (vectorised), record it, print the goals.

The recording (default ``runs/<scenario>-sim-<timestamp>/run.mcap``) has the odom, beta, cmd,
graph and status channels a distributed run has, so ``zflock analyze`` reads both alike.
``--json`` prints one JSON object on stdout: the Goals keys at top level, plus ``precondition``,
``recording``, ``scenario``, ``seed``, ``wall_s`` and ``steps_per_s``.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import msgspec

from zflock import config, metrics
from zflock.errors import ScenarioError
from zflock.recording import Recorder, RunInfo
from zflock.world.sim import simulate

RUNS_DIR = Path("runs")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help=f"built-in name ({', '.join(config.builtin_names())}) or a TOML file")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--robots", type=int, help="override the number of robots (not for explicit layouts)")
    p.add_argument("--duration", type=float, metavar="SECONDS", help="override the simulated duration")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--out", type=Path, metavar="DIR", help="record to DIR/run.mcap (default: a fresh runs/<scenario>-sim-<timestamp>/)")
    out.add_argument("--no-record", action="store_true", help="do not write a recording")
    p.add_argument("--json", action="store_true", help="print one JSON object (goals and precondition) on stdout, nothing else")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def with_duration(scn: config.Scenario, seconds: float) -> config.Scenario:
    """``scn`` lasting ``seconds``, validated like a file (so the message names timing.duration)."""
    timing = msgspec.structs.replace(scn.timing, duration=seconds)
    scn = config.parse_scenario(config.to_toml(msgspec.structs.replace(scn, timing=timing)), "--duration")
    if scn.ticks < 1:
        raise ScenarioError(f"--duration {seconds}: shorter than one tick (dt = {scn.timing.dt} s)")
    return scn


def _run_id(name: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.\-]+", "_", name).strip("_.-")[:40] or "scenario"
    return f"{safe}-sim-{time.strftime('%Y%m%d-%H%M%S')}"


def _fresh_dir(base: Path, run: str) -> tuple[Path, str]:
    """A new directory runs/<run>[-n] (two runs started in the same second get different ones)."""
    for n in range(1, 1000):
        rid = run if n == 1 else f"{run}-{n}"
        path = base / rid
        try:
            path.mkdir(parents=True)
        except FileExistsError:
            continue
        except OSError as exc:
            raise ScenarioError(f"cannot create {path}: {exc}") from exc
        return path, rid
    raise ScenarioError(f"no fresh run directory under {base}")


def run(args: argparse.Namespace) -> int:
    scn = config.load_scenario(args.scenario, seed=args.seed, robots=args.robots)
    if args.duration is not None:
        scn = with_duration(scn, args.duration)
    run_id = _run_id(scn.name)
    path: Path | None = None
    if not args.no_record:
        if args.out is None:
            out_dir, run_id = _fresh_dir(RUNS_DIR, run_id)
        else:
            out_dir = args.out
            if (out_dir / "run.mcap").exists():
                raise ScenarioError(f"{out_dir / 'run.mcap'} exists: choose a fresh --out directory")
        path = out_dir / "run.mcap"
    progress = not (args.quiet or args.json)
    if path is None:
        result = simulate(scn, run=run_id, progress=progress)
    else:
        with Recorder(path, RunInfo.for_scenario(scn, run_id, "sim")) as rec:
            result = simulate(scn, recorder=rec, run=run_id, progress=progress)
    goals = result.goals
    if args.json:
        doc = msgspec.to_builtins(goals)
        doc.update(
            precondition=msgspec.to_builtins(result.precondition),
            recording=None if path is None else str(path),
            scenario=scn.name,
            seed=scn.seed,
            wall_s=result.wall_s,
            steps_per_s=result.steps_per_s,
        )
        sys.stdout.write(msgspec.json.encode(doc).decode() + "\n")
        return 0
    print(metrics.goals_table(goals, title=f"{scn.name} (seed {scn.seed})"))
    print(f"simulated {goals.ticks} ticks in {result.wall_s:.2f} s ({result.steps_per_s:,.0f} steps/s)")
    if path is not None:
        print(f"recorded to {path}")
    return 0
