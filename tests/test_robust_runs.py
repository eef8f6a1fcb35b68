"""The robust controller (``[controller] kind = "robust"``, agent/robust.py) in the distributed
runtime: real router, world, recorder and robot processes (``zflock run``), read back from MCAP.

- On a perfect radio a lockstep robust run equals ``zflock sim`` of the same scenario within 1e-9
  (the sim models its extrapolation and clamp), and differs from the plain law's.
- At 90 % loss of the states each robot receives (seeded, lockstep) the robust flock is connected
  at every tick once its memory has filled (the first few ticks: the t = 0 exchange is lossy too)
  and reaches speed consensus, using remembered neighbours' older states; the plain law on the same
  radio and start is split at nearly every tick and never reaches speed consensus (slow suite).
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
from helpers import write_scenario
from test_runtime import check_equals_sim, messages, zflock_run

from zflock import keys
from zflock.agent import robust
from zflock.config import Scenario, load_scenario, with_faults, with_overrides
from zflock.world.neighbours import connected
from zflock.world.sim import simulate

LOSS = 0.9
LOSSY_S = 20.0  # simulated seconds of the lossy runs
START_TICKS = 20  # the robust graph may be split while its memory fills (5 ticks measured at 0.9 loss)


def test_lockstep_robust_equals_sim(tmp_path):
    """Kills: robots running the plain law whatever the kind (the robust sim differs from plain by
    far more than 1e-9 within 2 s), the kind not reaching the robots (the scenario served by the
    world), the sim's extrapolation or clamp unlike the robots'."""
    path = write_scenario(tmp_path / "robust.toml", with_overrides(load_scenario("paper-free"), controller="robust"), duration=2.0)
    short = load_scenario(path)
    assert short.controller.kind == "robust", path.read_text()
    plain = simulate(with_overrides(short, controller="plain"), keep_trajectory=True).trajectory
    robust = simulate(short, keep_trajectory=True).trajectory
    apart = float(np.max(np.abs(plain[..., :2] - robust[..., :2])))
    assert apart > 1e-6, f"paper-free 2 s: robust and plain sims differ by only {apart} m: the comparison would not tell them apart"
    _g, run = zflock_run(path, tmp_path / "out")
    check_equals_sim(short, [run], "paper-free robust 2 s")


def test_lockstep_robust_clamps_like_sim_and_counts_it(tmp_path):
    """Headings spread over [-20, 20] rad (continuous): the plain heading law exceeds the theorem's
    tau bound; the robust robots clamp every such command, count it (health ``clamped``), and the
    run still equals ``zflock sim``. Kills: the node's counter not wired, the clamp not applied in
    the robot process (a recorded |tau| above the bound), the sim's clamp unlike the robots'."""
    scn = with_overrides(load_scenario("paper-free"), controller="robust", duration=0.5)
    scn = msgspec.structs.replace(scn, init=msgspec.structs.replace(scn.init, theta_range=(-20.0, 20.0)))
    path = write_scenario(tmp_path / "wide.toml", scn)
    g, run = zflock_run(path, tmp_path / "out")
    check_equals_sim(load_scenario(path), [run], "paper-free robust 0.5 s, headings in [-20, 20]")
    clamped = sum(c.get("clamped", 0) for n, c in g["health"].items() if n.startswith("robot"))
    bound = robust.command_bounds(scn)
    taus = [abs(c.tau) for c in messages(run / "run.mcap", keys.cmd("RUN", 0))]
    assert clamped > 0 and max(taus) <= bound.tau, f"headings in [-20, 20]: {clamped} commands clamped, max |tau| {max(taus)}, bound {bound.tau}"


def lossy(tmp_path, kind: str) -> tuple[Scenario, dict, list, list[int]]:
    """paper-free for LOSSY_S with LOSS of the received states: (scenario, zflock run's JSON,
    commands, the ticks whose recorded graph is not connected)."""
    scn = with_faults(with_overrides(load_scenario("paper-free"), duration=LOSSY_S, controller=kind), [f"loss={LOSS}"])
    path = write_scenario(tmp_path / f"{kind}.toml", scn)
    g, run = zflock_run(path, tmp_path / kind)
    graphs = messages(run / "run.mcap", keys.graph("RUN"))
    assert len(graphs) == scn.ticks, f"{kind}: {len(graphs)} graph messages for {scn.ticks} ticks"
    split = [m.tick for m in graphs if not connected(scn.robots, np.array(m.src, dtype=np.int64), np.array(m.dst, dtype=np.int64))]
    return scn, g, messages(run / "run.mcap", keys.cmd("RUN", 0)), split


def summary(g: dict) -> dict:
    return {k: g[k] for k in ("connected", "t_speed_s", "t_heading_s", "d_min", "max_abs_u", "max_abs_tau", "bound_u", "bound_tau")}


def stale_uses(cmds: list) -> int:
    """Neighbour states a command used that were older than the tick before it (remembered ones)."""
    return sum(1 for c in cmds for t in c.neighbour_ticks if t < c.tick - 1)


@pytest.mark.slow  # ~40 s of real processes: with its plain counterpart below
def test_robust_meets_connectivity_and_speed_consensus_at_90_percent_loss(tmp_path):
    """Kills: the robust controller not wired into the robots (then it runs as plain: no command
    uses a state older than tick k-1, and speed consensus is never reached), a TTL memory that
    forgets at once, extrapolation off (kept edges drift), a clamp that breaks the law."""
    scn, g, cmds, split = lossy(tmp_path, "robust")
    info = f"paper-free {LOSSY_S} s lockstep, loss {LOSS}, robust ttl {scn.controller.ttl}: {summary(g)}, graph split at ticks {split[:20]}"
    # Connected at every tick once the memory has filled. Not from tick 1 (the goals' `connected`):
    # the t = 0 states cross the same lossy radio, so the first commands know few neighbours (5
    # ticks measured); the plain law is split at nearly every tick to the end.
    assert g["t_speed_s"] is not None and all(k < START_TICKS for k in split), info
    assert not g["collisions"] and g["max_abs_u"] <= g["bound_u"] and g["max_abs_tau"] <= g["bound_tau"], info
    assert len(cmds) == scn.robots * scn.ticks, f"{len(cmds)} commands recorded, {scn.robots} x {scn.ticks} expected"
    assert stale_uses(cmds) > len(cmds), f"{info}: only {stale_uses(cmds)} remembered states used in {len(cmds)} commands"


@pytest.mark.slow
def test_plain_law_fails_where_robust_succeeds_at_90_percent_loss(tmp_path):
    """The comparison: the same start, radio and seed with the plain law is split at most ticks and
    never reaches speed consensus (measured: split at all 2000 ticks, ~5 edges against the robust
    run's ~62). Kills a test of the robust run that would pass for any controller."""
    scn, g, cmds, split = lossy(tmp_path, "plain")
    info = f"paper-free {LOSSY_S} s lockstep, loss {LOSS}, plain: {summary(g)}, graph split at {len(split)} of {scn.ticks} ticks"
    late = [k for k in split if k >= START_TICKS]
    assert g["t_speed_s"] is None and not g["connected"] and len(late) > scn.ticks // 2, info
    assert stale_uses(cmds) == 0, f"{info}: the plain law used {stale_uses(cmds)} states older than the tick before"
