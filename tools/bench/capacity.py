"""zflock's runtime against its own shape's floor (``bench.skeleton``), measured in one benchmark run.

- ``skeleton_rows``: lockstep paper-free through the skeleton, beside zflock's lockstep figures
  from the same run: ticks/s and CPU per tick by process kind, each as zflock / skeleton.
- ``capacity_rows``: realtime capacity, the headline number: the largest flock (random layout)
  whose robots meet >= 99 % of their control deadlines at each control rate, for zflock and the
  skeleton, up a ladder of flock sizes (a size that misses ends its ladder, after one try halfway
  back to the last size met).
"""

from __future__ import annotations

import sys
from pathlib import Path

import msgspec

from zflock.config import Scenario, Timing, load_scenario
from zflock.tools.bench import skeleton

MET = 0.99  # deadlines met for a flock size to count
LADDER = (10, 20, 30, 40, 50, 60, 70, 80)


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}x" if b else "n/a"


def skeleton_rows(free: Scenario, base: Path, zflock: dict | None) -> list[tuple[str, str, str]]:
    """The skeleton's lockstep run of ``free``; ratios against ``zflock`` (``runtime.distributed``'s result) if given."""
    print(f"skeleton lockstep: {free.robots} robots, {free.ticks} ticks ...", file=sys.stderr)
    sk = skeleton.run(free, base / "skeleton-lockstep")
    ticks = max(sk["ticks"], 1)
    tps = sk["ticks"] / sk["wall_s"]
    rows = [(f"skeleton lockstep, {free.robots} robots, {sk['ticks']} ticks", f"{sk['wall_s']:.1f} s wall", f"{tps:.0f} ticks/s")]
    z_tps = zflock["ticks"] / zflock["wall_s"] if zflock else None
    if z_tps:
        rows.append(("  zflock / skeleton, ticks/s", f"{z_tps:.0f} / {tps:.0f}", f"{_ratio(z_tps, tps)} (target >= 0.8x)"))
    rows.append(("  CPU per tick, all processes", f"{sk['cpu_total'] / ticks * 1e6:.0f} us", ""))
    z_cpu = _by_kind(zflock["cpu"], free.robots) if zflock else {}
    for kind, s in sk["cpu"].items():
        us = s / ticks * 1e6
        z = z_cpu.get(kind)
        note = f"zflock {z / max(zflock['ticks'], 1) * 1e6:.0f} us: {_ratio(z / max(zflock['ticks'], 1) * 1e6, us)}" if z is not None else ""
        rows.append((f"  CPU per tick, {kind}", f"{us:.0f} us", note))
    return rows


def _by_kind(cpu: dict[str, float], robots: int) -> dict[str, float]:
    out = {"robot (each)": sum(v for k, v in cpu.items() if k.startswith("robot")) / max(robots, 1)}
    out.update({k: v for k, v in cpu.items() if not k.startswith("robot")})
    return out


def _realtime(n: int, hz: float, duration: float) -> Scenario:
    scn = load_scenario("random", robots=n)
    return msgspec.structs.replace(
        scn, timing=Timing(dt=scn.timing.dt, duration=duration),
        runtime=msgspec.structs.replace(scn.runtime, mode="realtime", control_hz=hz),
    )


def _zflock_met(scn: Scenario, folder: Path) -> tuple[float, float]:
    """(deadlines met, robot CPU per control step [us]) of one zflock realtime run."""
    from zflock.tools.bench.runtime import distributed  # the zflock side of the same harness

    r = distributed(scn, folder, recorder=True)
    robots = [c for name, c in r["health"].items() if name.startswith("robot")]
    steps = sum(c.get("control_steps", 0) for c in robots)
    misses = sum(c.get("deadline_misses", 0) for c in robots)
    robot_cpu = sum(v for k, v in r["cpu"].items() if k.startswith("robot"))
    return (steps / (steps + misses) if steps + misses else 0.0), robot_cpu / max(steps, 1) * 1e6


def _skeleton_met(scn: Scenario, folder: Path) -> tuple[float, float]:
    r = skeleton.run(scn, folder)
    steps, misses = r["steps"], r["misses"]
    return (steps / (steps + misses) if steps + misses else 0.0), r["cpu"]["robot (each)"] * scn.robots / max(steps, 1) * 1e6


def capacity_rows(base: Path, rates: tuple[float, ...], duration: float) -> list[tuple[str, str, str]]:
    rows: list[tuple[str, str, str]] = []
    for hz in rates:
        best = {kind: _largest_met(kind, measure, hz, duration, base, rows) for kind, measure in (("skeleton", _skeleton_met), ("zflock", _zflock_met))}
        rows.append((f"realtime capacity at {hz:g} Hz (>= 99 % deadlines)", f"zflock {best['zflock']}, skeleton {best['skeleton']} robots",
                     f"{_ratio(best['zflock'], best['skeleton'])} (target >= 0.8x and >= 40 robots)"))
    return rows


def _largest_met(kind: str, measure, hz: float, duration: float, base: Path, rows: list) -> int:
    """Up the LADDER to the first size that misses, then one try halfway back (the ratios at half a
    rung's resolution); each run's row appended to ``rows``. -> the largest size met (0: none)."""

    def meets(n: int) -> bool:
        print(f"capacity: {kind}, {n} robots at {hz:g} Hz, {duration:g} s ...", file=sys.stderr)
        met, cpu_us = measure(_realtime(n, hz, duration), base / f"cap-{kind}-{hz:g}-{n}")
        rows.append((f"  {kind}, {n} robots at {hz:g} Hz", f"{met * 100:.2f} % deadlines met", f"robot CPU per step {cpu_us:.0f} us"))
        return met >= MET

    best = 0
    for lo, hi in zip((0, *LADDER), LADDER):
        if meets(hi):
            best = hi
            continue
        if lo and meets(mid := (lo + hi) // 2):
            best = mid
        break
    return best
