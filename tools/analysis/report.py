"""What ``zflock analyze`` reports about one recording (``Analysis``, ``report``) and two runs side by side."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from zflock.recording import invalid_topic, open_recording
from zflock.tools.analysis.comm import comm_stats, comm_table
from zflock.tools.analysis.goals import braked_entries, braking, goals, min_distances
from zflock.tools.analysis.replay import Replay, load
from zflock.world.goals import Goals, Precondition, goals_table


@dataclass
class Analysis:
    replay: Replay
    goals: Goals
    precondition: Precondition
    comm: dict | None
    d_min: np.ndarray | None  # (T,) per tick, if computed vectorised
    braking: dict = field(default_factory=lambda: {"robots": {}, "total_ticks": 0, "total_s": 0.0})  # goals.braking

    def recording_info(self) -> dict:
        rec, rp = self.replay.rec, self.replay
        last = rp.statuses[-1] if rp.statuses else None
        return {
            "path": str(rec.path),
            "run": rec.info.run,
            "mode": rec.info.mode,
            "scenario": rp.scn.name,
            "seed": rec.info.seed,
            "host": rec.info.host,
            "zflock_version": rec.info.version,
            "truncated": rec.truncated,
            "note": rec.note,
            "corrupt_chunks": rec.corrupt_chunks,
            "undecodable": dict(rp.bad),
            "invalid_samples": rp.counts.get(invalid_topic(rec.info.run), 0),
            "messages": rp.counts,
            "recorder": rec.summary,
            "first_tick": int(rp.ticks[0]),
            "commands_missing": rp.commands_missing,
            "status": None if last is None else {"state": last.state, "tick": last.tick, "reason": last.reason},
            **parts_info(rp),
        }

    def as_json(self) -> dict:
        out = msgspec.to_builtins(self.goals)
        out["precondition"] = msgspec.to_builtins(self.precondition)
        out["scenario"] = self.replay.scn.name
        out["controller"] = self.replay.scn.controller.kind
        out["seed"] = self.replay.rec.info.seed
        out["recording"] = self.recording_info()
        out["comm"] = self.comm
        out["health"] = self.replay.health
        out["braking"] = self.braking
        return out


def analyze(path: str | Path, *, progress: bool = False) -> Analysis:
    """Everything ``zflock analyze`` reports about one recording."""
    rec = open_recording(path)
    rp = load(rec, progress=progress)
    d_min = min_distances(rp)
    entries = braked_entries(rp)
    g, pre = goals(rp, d_min, entries)
    return Analysis(rp, g, pre, comm_stats(rp), d_min, braking(rp, entries))


def report(a: Analysis, verbose: bool = False) -> str:
    info = a.recording_info()
    ctl = a.replay.scn.controller.kind
    lines = [f"{info['path']}: run {info['run']!r} ({info['mode']}), scenario {info['scenario']!r}, controller {ctl}, seed {info['seed']}"]
    if info["truncated"]:
        lines.append(f"WARNING: {info['note']}; analysed up to the last complete chunk")
    if info["corrupt_chunks"]:
        lines.append(f"WARNING: {info['corrupt_chunks']} corrupt chunks skipped")
    if info["undecodable"]:
        lines.append("WARNING: messages dropped: " + ", ".join(f"{k} {v}" for k, v in sorted(info["undecodable"].items())))
        for reason, err in sorted(a.replay.first_error.items()):
            lines.append(f"  first {reason}: {err}")
    if info["invalid_samples"]:
        lines.append(f"note: the recorder kept {info['invalid_samples']} invalid samples on {invalid_topic(info['run'])}")
    if info["recorder"] and info["recorder"]["drops"]:
        lines.append("note: recorder drops: " + ", ".join(f"{k} {v}" for k, v in sorted(info["recorder"]["drops"].items())))
    if info["first_tick"] != 0:
        lines.append(f"note: odometry starts at tick {info['first_tick']}; the precondition is checked there")
    if info["commands_missing"]:
        what = "dropped in transit or robots dead" if info["mode"] == "realtime" else "ticks at which robots were dead"
        lines.append(f"note: {info['commands_missing']} commands missing from the recording (gaps in command seq: {what})")
    lines += parts_lines(info)
    lines += braking_lines(a.braking)
    if info["status"] and info["status"]["state"] != "done":
        lines.append(f"note: last world status {info['status']['state']} {info['status']['reason']}".rstrip())
    for w in a.precondition.warnings:
        lines.append(f"warning: {w}")
    lines.append(goals_table(a.goals, title=f"{info['scenario']} (seed {info['seed']})"))
    if a.comm is not None:
        lines.append(comm_table(a.comm))
    lines += health_lines(a.replay.health, verbose)
    return "\n".join(lines)


def braking_lines(b: dict) -> list[str]:
    """Robots the world braked (no fresh command): one line, robots by id, and the total."""
    if not b["robots"]:
        return []
    per = ", ".join(f"robot {r} {v['ticks']} ticks (longest {v['longest_s']:.2f} s)" for r, v in sorted(b["robots"].items(), key=lambda rv: int(rv[0])))
    return [
        f"note: braked by the world (no fresh command): {per}; total {b['total_ticks']} robot-ticks ({b['total_s']:.2f} s);"
        " the goals leave a robot out while braked (its body still counts in the min distance)"
    ]


def _robot_id(node: str) -> int | None:
    return int(node[5:]) if node.startswith("robot") and node[5:].isdigit() else None


def health_lines(health: dict[str, dict[str, int]], verbose: bool = False) -> list[str]:
    """The nodes' nonzero counters: one line per other node, robots folded into one line (sum, and
    the robot with the most, or "each" when all have the same) unless ``verbose``, then one line
    per robot in id order."""
    def line(name: str, counters: dict[str, int]) -> str | None:
        nonzero = {k: v for k, v in counters.items() if v}
        return f"health {name}: " + ", ".join(f"{k} {v}" for k, v in sorted(nonzero.items())) if nonzero else None

    robots = sorted((i, node) for node in health if (i := _robot_id(node)) is not None)
    out = [line(node, c) for node, c in sorted(health.items()) if _robot_id(node) is None]
    if verbose:
        out += [line(node, health[node]) for _i, node in robots]
    elif robots:
        per: dict[str, list[tuple[int, str]]] = {}
        for _i, node in robots:
            for k, v in health[node].items():
                per.setdefault(k, []).append((v, node))
        parts = []
        for k, vals in sorted(per.items()):
            total, (top, who) = sum(v for v, _ in vals), max(vals, key=lambda vn: vn[0])
            if total:
                same = len(vals) == len(robots) and all(v == top for v, _ in vals)
                parts.append(f"{k} {total} ({'each' if same else 'max ' + who} {top})")
        if parts:
            out.append(f"health {len(robots)} robots (sum; -v for each): " + ", ".join(parts))
    return [x for x in out if x]


_COMPARED = ("t_heading_s", "t_speed_s", "d_min", "connected", "max_abs_u", "max_abs_tau", "bound_u", "bound_tau",
             "obstacle_clearance", "robots", "ticks", "precondition_ok", "v1_0", "collisions", "obstacle_contacts",
             "clips_u", "clips_tau", "duration_s")


def deltas(a: Goals, b: Goals) -> dict[str, float | None]:
    """b - a per numeric goal (None where either is missing; booleans as 0/1)."""
    out: dict[str, float | None] = {}
    for name in _COMPARED:
        va, vb = getattr(a, name), getattr(b, name)
        out[name] = None if va is None or vb is None else float(vb) - float(va)
    return out


def compare_table(a: Analysis, b: Analysis) -> str:
    d = deltas(a.goals, b.goals)

    def fmt(v: object) -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return str(v)
        if isinstance(v, int):
            return str(v)
        return f"{v:.4g}"

    ga, gb = msgspec.to_builtins(a.goals), msgspec.to_builtins(b.goals)
    width = max(map(len, _COMPARED))
    lines = [f"A = {a.replay.rec.path}", f"B = {b.replay.rec.path}", f"  {'goal':<{width}} {'A':>12} {'B':>12} {'B - A':>12}"]
    for name in _COMPARED:
        lines.append(f"  {name:<{width}} {fmt(ga[name]):>12} {fmt(gb[name]):>12} {fmt(d[name]):>12}")
    if a.comm is not None and b.comm is not None:
        lines.append(f"  {'loss rate':<{width}} {a.comm['loss_rate']:>12.4g} {b.comm['loss_rate']:>12.4g} {b.comm['loss_rate'] - a.comm['loss_rate']:>12.4g}")
    return "\n".join(lines)


def parts_info(rp: Replay) -> dict:
    """How the run was recorded: files, recording gaps (odometry ticks no file holds), messages taken once."""
    files = [str(p.path) for p in getattr(rp.rec, "parts", ())] or [str(rp.rec.path)]
    return {"parts": files, "gaps": [list(g) for g in rp.gaps or []], "duplicates": rp.duplicates or {}}


def parts_lines(info: dict) -> list[str]:
    lines = []
    if len(info["parts"]) > 1:
        taken = sum(info["duplicates"].values())
        lines.append(f"note: one run in {len(info['parts'])} files ({', '.join(Path(p).name for p in info['parts'])})"
                     + (f"; {taken} messages held by two files taken once" if taken else ""))
    if info["gaps"]:
        shown = ", ".join(f"{g[0]}..{g[1]}" for g in info["gaps"][:10])
        lines.append(f"note: recording gaps (ticks no file holds): {shown}" + (" ..." if len(info["gaps"]) > 10 else ""))
    return lines
