"""``zflock faults``: the fault campaign, one table: fault and level -> every goal, plain against robust,
on the paper's two studies (issue 13, item 5).

Each row is a full-length run of the study with one ``[faults]`` setting, run by ``zflock sim``,
whose radio model (``world.sim_radio``) is the robots' own: the same keyed fates, inboxes and
memories, equal to real lockstep runs within 1e-9 (tests/test_faults_radio.py runs both). So a
row here is what ``zflock run`` of that scenario gives, in seconds instead of minutes; any row
can be re-run in real processes with ``zflock run STUDY --fault KEY=VALUE ...`` (its "settings").

Delays are simulated milliseconds, as ticks of the study's dt (lockstep). A radio partition cuts
robots 10-14 (the outer circle's eastern arc) from the other ten, both ways, from t = 20 s.

Verdict per row: no pair closer than r0, no obstacle contact, heading and speed converged, the
commands within the theorem's bounds, and the graph connected at every tick -- except, under a
partition, inside its window and up to ``REJOIN_S`` after it ends (then: "rejoined at").

Ctrl-C or SIGTERM stops the campaign: the row under way is stopped with its processes (and
network namespaces), the rows so far are printed and written, and the exit status is 130.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from zflock.config import Scenario, load_scenario, with_faults
from zflock.errors import ScenarioError
from zflock.world.goals import Goals

PARTITIONED = [10, 11, 12, 13, 14]
PARTITION_START_S = 20.0
REJOIN_S = 1.0
STUDIES = ("paper-free", "paper-obstacle")
CONTROLLERS = ("plain", "robust")


@dataclass(frozen=True)
class Level:
    name: str
    settings: list[str] = field(default_factory=list)  # ``--fault KEY=VALUE`` items
    delay_ms: float = 0.0  # turned into ticks of the study's dt
    jitter_ms: float = 0.0
    partition_s: float = 0.0

    def scenario(self, scn: Scenario) -> Scenario:
        items = list(self.settings)
        dt_ms = scn.timing.dt * 1e3
        if self.delay_ms:
            items.append(f"delay_ticks={round(self.delay_ms / dt_ms)}")
        if self.jitter_ms:
            items.append(f"jitter_ticks={round(self.jitter_ms / dt_ms)}")
        if self.partition_s:
            items.append(f"partitions=[{{robots={PARTITIONED}, start_s={PARTITION_START_S}, duration_s={self.partition_s}}}]")
        return with_faults(scn, items) if items else scn

    def window(self) -> tuple[float, float] | None:
        return (PARTITION_START_S, PARTITION_START_S + self.partition_s) if self.partition_s else None


LEVELS = [
    Level("none"),
    *(Level(f"loss {p:g}", [f"loss={p}"]) for p in (0.3, 0.7, 0.9, 0.95)),
    Level("burst loss GE 0.1/0.2 (1/3 lost, bursts of 5)", ["burst_p_good_bad=0.1", "burst_p_bad_good=0.2"]),
    Level("burst loss GE 0.02/0.02 (1/2 lost, bursts of 50)", ["burst_p_good_bad=0.02", "burst_p_bad_good=0.02"]),
    *(Level(f"delay {ms:g} ms", delay_ms=ms) for ms in (50, 200, 500)),
    Level("delay 100 ms + U[0, 200] ms jitter", delay_ms=100, jitter_ms=200),
    Level("reorder 0.3 (hold 2 ticks)", ["reorder=0.3"]),
    Level("duplicate 0.3", ["duplicate=0.3"]),
    *(Level(f"radio partition {s:g} s, 5 of 15", partition_s=s) for s in (5, 15, 60)),
]


def _study(study: str, controller: str) -> Scenario:
    scn = load_scenario(study)
    return msgspec.structs.replace(scn, controller=msgspec.structs.replace(scn.controller, kind=controller))


def _row(study: str, controller: str, level: Level) -> dict:
    scn = level.scenario(_study(study, controller))
    from zflock.world.sim import simulate  # in the worker: numpy and the laws load there

    t0 = time.perf_counter()
    g = simulate(scn).goals
    wall = time.perf_counter() - t0
    goals = msgspec.to_builtins(g)
    return {
        "study": study, "controller": controller, "level": level.name, "settings": _settings(scn),
        "r0": scn.params.r0, "verdict": verdict(goals, scn.params.r0, level.window()), "goals": goals, "wall_s": round(wall, 2),
    }


def _process_row(study: str, controller: str, level) -> dict:
    from zflock.tools import faults_real

    scn = _study(study, controller)
    got = faults_real.run_row(scn, level)
    if "error" in got:  # the row says so; the campaign goes on
        return {"study": study, "controller": controller, "level": level.name, "settings": "", "r0": scn.params.r0,
                "verdict": [f"run failed: {got['error']} (logs in {got['logs']})"], "goals": None, "wall_s": got["wall_s"]}
    doc = got["doc"]
    goals = {k: doc[k] for k in Goals.__struct_fields__ if k in doc}  # the analysis' JSON holds the goals at its top
    # Splits are allowed while someone is braked by the fault (dead, cut off) and REJOIN_S after.
    braked = doc.get("braking", {}).get("robots", {})
    last = max((v["last_tick"] for v in braked.values()), default=None)
    window = (faults_real.FAULT_AT_S, last * scn.timing.dt) if last is not None else None
    gaps = doc.get("recording", {}).get("gaps", [])
    return {
        "study": study, "controller": controller, "level": level.name, "settings": "", "r0": scn.params.r0,
        "verdict": verdict(goals, scn.params.r0, window), "goals": goals, "wall_s": got["wall_s"],
        "braked": {k: {"ticks": v["ticks"], "first_tick": v["first_tick"], "last_tick": v["last_tick"]} for k, v in braked.items()},
        "recording_gaps": gaps,
    }


def _settings(scn: Scenario) -> str:
    f = scn.faults
    if f is None:
        return ""
    default = msgspec.to_builtins(type(f)())
    return " ".join(f"{k}={json.dumps(v).replace(' ', '')}" for k, v in msgspec.to_builtins(f).items() if v != default[k])


def verdict(g: dict, r0: float, window: tuple[float, float] | None) -> list[str]:
    """The goals a run missed ([] = all met); a split inside a partition's window (+ REJOIN_S) is allowed."""
    bad = []
    if g["collisions"]:
        bad.append(f"collision at {g['collisions']} ticks (d_min {g['d_min']:.3f} < r0 {r0:g})")
    if g["obstacle_contacts"]:
        bad.append(f"obstacle contact at {g['obstacle_contacts']} ticks")
    if g["t_heading_s"] is None:
        bad.append("heading not converged")
    if g["t_speed_s"] is None:
        bad.append("speed not converged")
    if g["max_abs_u"] > g["bound_u"]:
        bad.append("|u| above its bound")
    if g["max_abs_tau"] > g["bound_tau"]:
        bad.append("|tau| above its bound")
    last = g["last_split_s"]
    if last is not None and (window is None or last > window[1] + REJOIN_S):
        bad.append(f"graph split at {g['split_ticks']} ticks, the last at {last:.2f} s")
    return bad


def _fmt(t: float | None, digits: int = 2) -> str:
    return "never" if t is None else f"{t:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = (
        "| study | controller | fault | d_min (r0 1) | obstacle clearance | connected | heading conv. (s) | speed conv. (s) "
        "| max \\|u\\| (bound) | max \\|tau\\| (bound) | goals |"
    )
    lines = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for r in rows:
        g = r["goals"]
        if g is None:
            lines.append(f"| {r['study']} | {r['controller']} | {r['level']} |" + " |" * 7 + f" **{'; '.join(r['verdict'])}** |")
            continue
        clearance = "" if g["obstacle_clearance"] is None else f"{g['obstacle_clearance']:.3f}"
        if g["last_split_s"] is None:
            conn = "every tick"
        else:
            conn = f"split {g['split_ticks']} ticks, last {g['last_split_s']:.2f} s"
        ok = "met" if not r["verdict"] else "**missed**: " + "; ".join(r["verdict"])
        if "braked" in r:  # a process row: what the world braked, what no recording holds
            ticks = sum(v["ticks"] for v in r["braked"].values())
            ok += f" (braked {ticks} robot-ticks" + (f"; recording gaps {r['recording_gaps']}" if r["recording_gaps"] else "") + ")"
        lines.append(
            f"| {r['study']} | {r['controller']} | {r['level']} | {g['d_min']:.3f} | {clearance} | {conn} | {_fmt(g['t_heading_s'])} | "
            f"{_fmt(g['t_speed_s'])} | {g['max_abs_u']:.2f} ({g['bound_u']:.0f}) | {g['max_abs_tau']:.2f} ({g['bound_tau']:.2f}) | {ok} |"
        )
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--studies", default=",".join(STUDIES), help=f"comma-separated scenarios (default {','.join(STUDIES)})")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated: plain, robust (default both)")
    p.add_argument("--levels", default="", help="only the levels whose name contains one of these comma-separated words (default all)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="runs at once (default: the machine's cores)")
    p.add_argument("--json", type=Path, help="also write every row (settings, goals, verdict) as JSON here")
    p.add_argument("--processes", action="store_true",
                   help="the process and network rows instead, in real processes (tools.faults_real; one at a time, minutes each; netns rows need root)")
    p.add_argument("--list", action="store_true", help="list the levels and exit")


def run(args: argparse.Namespace) -> int:
    from zflock.tools import faults_real

    if args.list:
        for lv in [*LEVELS, *faults_real.PROCESS_LEVELS]:
            print(lv.name)
        return 0
    studies = [s for s in args.studies.split(",") if s]
    controllers = [c for c in args.controllers.split(",") if c]
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad or not controllers:
        raise ScenarioError(f"--controllers: {bad or 'none'}; choose from {', '.join(CONTROLLERS)}")
    if args.jobs < 1:
        raise ScenarioError(f"--jobs {args.jobs}: at least 1")
    for s in studies:
        load_scenario(s)  # a bad name fails here, with the loader's message
    words = [w.strip() for w in args.levels.split(",") if w.strip()]
    every = faults_real.PROCESS_LEVELS if args.processes else LEVELS
    levels = [lv for lv in every if not words or any(w in lv.name for w in words)]
    if not levels:
        raise ScenarioError(f"--levels {args.levels!r} matches none of: {', '.join(lv.name for lv in every)}")
    if args.processes and any(lv.kind == "netns" for lv in levels) and (why := faults_real.netns_unavailable()):
        raise ScenarioError(f"--processes: the network partition rows {why}; leave them out with --levels")
    jobs = [(s, c, lv) for s in studies for lv in levels for c in controllers]
    t0 = time.perf_counter()
    rows: list[dict] = []
    # SIGTERM as Ctrl-C: the row's finally stops its distributed run and removes its namespaces
    # (a plain SIGTERM would leave 18 processes running), and the rows so far are still printed.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    interrupted = False
    try:
        if args.processes:  # one at a time: each is a whole distributed run on this machine
            for k, job in enumerate(jobs, 1):
                rows.append(_process_row(*job))
                if args.json:  # after every row: hours of runs are not lost to a late failure
                    args.json.write_text(json.dumps(rows, indent=1) + "\n")
                _progress(k, len(jobs), rows[-1], f" ({rows[-1]['wall_s']} s)")
        else:
            pool = concurrent.futures.ProcessPoolExecutor(max_workers=min(args.jobs, len(jobs)))
            try:
                futures = [pool.submit(_row, *j) for j in jobs]
                for k, fut in enumerate(futures, 1):
                    rows.append(fut.result())
                    _progress(k, len(jobs), rows[-1])
            finally:
                pool.shutdown(cancel_futures=True)  # interrupted: the rows not yet begun are not run
    except KeyboardInterrupt:
        interrupted = True
        print(f"zflock faults: interrupted after {len(rows)} of {len(jobs)} rows", file=sys.stderr)
    finally:
        signal.signal(signal.SIGTERM, previous)
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    cmd = "zflock faults " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["faults"] else "zflock faults"
    how = "distributed lockstep runs" if args.processes else "runs of zflock sim"
    print(f"`{cmd.strip()}` ({stamp}, {len(rows)} {how} in {time.perf_counter() - t0:.0f} s{', interrupted' if interrupted else ''})\n")
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 130 if interrupted else 0


def _progress(k: int, n: int, row: dict, extra: str = "") -> None:
    print(f"zflock faults: {k}/{n} {row['study']} {row['controller']} {row['level']}{extra}", file=sys.stderr)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt
