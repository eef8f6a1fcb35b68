"""Radio faults end to end: a scenario's ``[faults]`` reaches every robot (``zflock run``: real
router, world, recorder and robot processes), is applied before the inbox, and ``zflock analyze``
measures per link what was injected, within sampling error.

Three short runs of 4 robots (12 links): lockstep with independent loss, reordering and
duplication (twice: seeded lockstep faults repeat exactly); lockstep with burst loss
(Gilbert–Elliott) and delay with jitter; realtime with a delay in wall ms on robot 0's links only,
measured against the clean links' age. Tolerances are 4 standard errors from the sample counts
(a Markov chain's variance factor for bursts), plus the end-of-run edge where a delayed state is
never delivered; each is in the failure message.
"""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from helpers import write_scenario
from test_runtime import check_equals_sim, goals_failed, trajectory, zflock_run

from zflock.config import load_scenario, with_faults, with_overrides
from zflock.world.sim import simulate


def _scenario(tmp_path, name: str, faults: list[str], mode: str = "lockstep", duration: float = 3.0):
    scn = with_faults(with_overrides(load_scenario("paper-free"), robots=4, duration=duration, mode=mode), faults)
    return write_scenario(tmp_path / f"{name}.toml", scn), scn


def _robots(g: dict, counter: str) -> int:
    return sum(c.get(counter, 0) for n, c in g["health"].items() if n.startswith("robot"))


def _near(what: str, measured: float, injected: float, tol: float, n: int) -> None:
    assert abs(measured - injected) <= tol, f"{what}: measured {measured:.4f}, injected {injected:.4f}, tolerance {tol:.4f} (n = {n})"


def _se(p: float, n: int) -> float:
    return math.sqrt(p * (1 - p) / n)


def test_lockstep_loss_reordering_duplication_measured_and_repeatable(tmp_path):
    """Kills: faults applied after the brain or only to the rx log (the trajectory equals sim), a
    radio clocked by wall time in lockstep (two runs differ), reordered/duplicated deliveries left
    out of the rx log or logged in arrival order (measured 0), a copy counted as a new state."""
    path, scn = _scenario(tmp_path, "lossy", ["loss=0.2", "reorder=0.1", "duplicate=0.1"], duration=2.0)
    runs = [zflock_run(path, tmp_path / f"out{i}") for i in range(2)]
    g = runs[0][0]
    f = g["comm"]["faults"]
    got, inj = f["faulted"], f["injected"]
    assert got["links"] == 12 and f["clean"] is None, f"4 robots in range: 12 links, all faulted: {f}"
    e, d = got["expected"], got["deliveries"]
    edge = 3 / scn.ticks  # a state held (reordered) in the last ticks is never delivered
    _near("loss 0.2", got["loss_rate"], inj["loss"], 4 * _se(0.2, e) + edge, e)
    _near("reorder 0.1", got["reorder_rate"], inj["reorder"], 4 * _se(0.1, d), d)
    distinct = round(d / (1 + got["duplicate_rate"]))
    _near("duplicate 0.1", got["duplicate_rate"], inj["duplicate"], 4 * _se(0.1, distinct), distinct)
    dup, injected = d - distinct, _robots(g, "injected_duplicate")
    # The robots count a copy when the radio takes a state; a state of the last ticks is never delivered.
    assert 0 <= injected - dup <= got["links"] * 3, f"measured {dup} duplicates, the robots injected {injected}"
    assert _robots(g, "state_wait_timeout") == 0, "a robot waited for a state its radio had lost or held"
    trajs = [trajectory(run / "run.mcap") for _g, run in runs]
    assert np.array_equal(trajs[0], trajs[1]), f"two lockstep runs of seed {scn.seed} with faults differ: not reproducible"
    clean = simulate(msgspec.structs.replace(scn, faults=None), keep_trajectory=True).trajectory
    assert np.abs(trajs[0][..., :2] - clean[..., :2]).max() > 1e-6, "20 % loss left the flock exactly as a perfect radio's: the brain never saw a fault"
    check_equals_sim(scn, [runs[0][1]], "4 robots, loss 0.2, reorder 0.1, duplicate 0.1")  # zflock sim models the same radio


def test_lockstep_burst_loss_and_delay_measured(tmp_path):
    """Gilbert–Elliott 0.05 / 0.25 (stationary loss 1/6, bursts of 4) and a delay of 2 + U{0..2}
    ticks. Kills: the chain ignored (loss in independent runs of ~1.2), a delayed state taken as
    lost (state_off_tick) or delivered on time (late 0), jitter exclusive of its top."""
    path, scn = _scenario(tmp_path, "burst", ["burst_p_good_bad=0.05", "burst_p_bad_good=0.25", "delay_ticks=2", "jitter_ticks=2"])
    g, _run = zflock_run(path, tmp_path / "out")
    c = g["comm"]
    f = c["faults"]
    got, inj = f["faulted"], f["injected"]
    e, d = got["expected"], got["deliveries"]
    rho = 1 - 0.05 - 0.25  # lag-1 correlation of the chain: its mean's variance grows by (1 + rho) / (1 - rho)
    edge = 5 / scn.ticks  # states delayed past the receiver's last tick count as lost
    _near("GE stationary loss", got["loss_rate"], inj["loss"], 4 * _se(inj["loss"], e) * math.sqrt((1 + rho) / (1 - rho)) + edge, e)
    bursts = round(got["lost"] / got["burst_mean"])
    sd = math.sqrt(1 - 0.25) / 0.25  # a stay in the bad state is geometric
    _near("mean burst (states)", got["burst_mean"], inj["burst_mean"], 4 * sd / math.sqrt(bursts) + 0.3, bursts)
    _near("delay (ticks)", f["delay_measured"], inj["delay_mean"], 4 * math.sqrt((3**2 - 1) / 12 / d), d)
    assert c["late_ticks"]["max"] == 4 and all(2 <= p["late_ticks_mean"] <= 4 for p in c["pairs"] if p["deliveries"]), c["late_ticks"]
    assert _robots(g, "state_off_tick") == 0, "a delayed state was refused as off its tick"
    assert _robots(g, "state_wait_timeout") == 0, "a robot waited for a state its radio was holding"
    check_equals_sim(scn, [_run], "4 robots, Gilbert-Elliott 0.05/0.25, delay 2 + U{0..2} ticks")


def test_robust_controller_under_loss_and_a_radio_partition_equals_sim(tmp_path):
    """The robust memory and a radio partition in real processes are what ``zflock sim`` models
    (world.sim_radio), and the partition is counted where it cut. Kills: a partition cutting the
    links inside the group or the world's, a memory the sim keeps otherwise (TTL, extrapolation from
    the state's own time), a cut window by wall time instead of the states' t_ns."""
    part = "partitions=[{robots=[0, 1], start_s=0.5, duration_s=1.0}]"
    path, scn = _scenario(tmp_path, "cut", ["loss=0.3", part], duration=2.5)
    scn = msgspec.structs.replace(scn, controller=msgspec.structs.replace(scn.controller, kind="robust", ttl=0.3))
    path = write_scenario(path, scn)
    g, run = zflock_run(path, tmp_path / "out")
    check_equals_sim(scn, [run], "4 robots, robust, loss 0.3, robots 0, 1 cut off over [0.5, 1.5) s")
    cut = {n: c.get("injected_partition", 0) for n, c in g["health"].items() if n.startswith("robot")}
    # 100 ticks of the window, 2 senders across the cut for each of the 4 receivers (before the loss draw).
    assert all(v == 200 for v in cut.values()), f"states cut per robot over 100 ticks x 2 senders across: {cut}"
    said = g["comm"]["faults"]["injected"]["partitions"]
    assert said == [{"robots": [0, 1], "start_s": 0.5, "duration_s": 1.0}], f"the analysis' injected partitions: {said}"


def test_realtime_delay_in_wall_ms_on_one_robots_links(tmp_path):
    """100 + U[0, 50] ms from the sending on the links from robot 0 only: their age at delivery is
    125 ms on average and at least 100 ms, the clean links' stays a few ms. Kills: the delay
    applied to every link or none, the age taken when the radio took the state rather than when
    it delivered it, the delay counted twice or from the arrival (age above 125 by the network's)."""
    path, scn = _scenario(tmp_path, "late", ["delay_ms=100", "jitter_ms=50", "senders=[0]"], mode="realtime", duration=4.0)
    g, _run = zflock_run(path, tmp_path / "out")
    c = g["comm"]
    f = c["faults"]
    pairs = [p for p in c["pairs"] if p["deliveries"]]
    faulted, clean = [p for p in pairs if p["sender"] == 0], [p for p in pairs if p["sender"] != 0]
    assert len(faulted) == 3 and len(clean) == 9, f"links from 0: {len(faulted)}, others {len(clean)}"
    assert min(p["age_ms_mean"] for p in faulted) > 100 > 50 > max(p["age_ms_mean"] for p in clean), f"faulted {faulted}\nclean {clean}"
    n = f["faulted"]["deliveries"]
    # Jitter U[0, 50] ms: sd 50 / sqrt(12). A state whose transport alone took longer than its delay
    # arrives later than drawn; 1 ms covers that tail on a loaded machine.
    _near("realtime delay (ms, age at delivery)", f["delay_measured"], f["injected"]["delay_mean"], 4 * 50 / math.sqrt(12 * n) + 1.0, n)


@pytest.mark.long  # ~3 min of 15 robot processes: run deliberately, result in FAULTS.md
@pytest.mark.timeout(1800)
def test_a_60_s_radio_partition_of_5_of_15_robots_heals_and_the_flock_meets_its_goals(tmp_path):
    """Issue 13's must-show, in real processes: paper-free, robots 10-14 lose the other ten (both
    ways) from t = 15 s (the flock formed) for 60 s. All 15 are back in one graph within a tick of
    the heal, no pair comes closer than r0, heading and speed converge, the commands stay within
    their bounds; the run equals ``zflock sim``'s model of the same radio within 1e-9.
    Kills: a partition that never heals (split to the end), one cutting the world's link (braked
    robots, the flock apart), a rejoin that needs more than the hysteresis rule (late)."""
    part = "partitions=[{robots=[10, 11, 12, 13, 14], start_s=15.0, duration_s=60.0}]"
    scn = with_faults(with_overrides(load_scenario("paper-free"), duration=80.0), [part])
    path = write_scenario(tmp_path / "cut.toml", scn)
    g, run = zflock_run(path, tmp_path / "out", timeout_s=1800)
    check_equals_sim(scn, [run], "paper-free, robots 10-14 cut off over [15, 75) s")
    assert g["split_ticks"] > 0 and g["last_split_s"] <= 75.0 + 0.011, f"split {g['split_ticks']} ticks, the last at {g['last_split_s']} s (healed at 75 s)"
    bad = [m for m in goals_failed(g) if m != "graph not connected"]
    assert not bad, f"after a 60 s partition: {bad}"
    cut = {n: c.get("injected_partition", 0) for n, c in g["health"].items() if n.startswith("robot")}
    # The cut-off five lost the others' states; a robot of the ten far from them never heard theirs.
    assert all(cut[f"robot{i}"] > 0 for i in range(10, 15)), f"states cut per robot: {cut}"
