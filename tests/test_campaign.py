"""The fault campaign (``zflock faults``) and the goals it judges by.

- ``GoalTracker`` counts the ticks at which the graph is split and the last of them, so a flock
  that split (a partition) and came back together says when;
- ``faults_cmd.verdict`` allows a split inside a partition's window only;
- ``zflock faults`` prints one row per (study, controller, level) with the goals of that run, the
  same as ``zflock sim`` of the scenario it names; bad arguments exit 2 with the reason.
"""

from __future__ import annotations

import json
from pathlib import Path

import msgspec
import numpy as np
import pytest
from helpers import zflock

from zflock.config import load_scenario, with_faults, with_overrides
from zflock.layouts import initial_state
from zflock.tools.faults_cmd import LEVELS, verdict
from zflock.world.goals import GoalTracker, check_precondition
from zflock.world.sim import simulate


def test_the_tracker_counts_split_ticks_and_the_last_and_a_graph_that_joins_again():
    """A line of 4 robots whose middle edge is missing at ticks 5..9: 5 split ticks, the last at
    t = 9 dt, connected False; joined again after. Kills: a tracker that stops checking once split
    (it would count 1), one that counts tick 0, one that ignores additions (split to the end)."""
    scn = with_overrides(load_scenario("paper-free"), robots=4)
    st = initial_state(scn)
    tracker = GoalTracker(scn, check_precondition(scn, st))
    line = (np.array([0, 1, 1, 2, 2, 3]), np.array([1, 0, 2, 1, 3, 2]))
    cut = (np.array([0, 1, 2, 3]), np.array([1, 0, 3, 2]))
    zero = np.zeros(4)
    for k in range(15):
        src, dst = cut if 5 <= k <= 9 else line
        tracker.update(k, round(k * scn.timing.dt * 1e9), st, zero, zero, src, dst)
    g = tracker.result()
    assert (g.split_ticks, g.last_split_s, g.connected) == (5, pytest.approx(9 * scn.timing.dt), False), (g.split_ticks, g.last_split_s)


def _goals(**kw) -> dict:
    g = {"collisions": 0, "obstacle_contacts": 0, "t_heading_s": 1.0, "t_speed_s": 1.0, "max_abs_u": 1.0, "bound_u": 2.0,
         "max_abs_tau": 1.0, "bound_tau": 2.0, "last_split_s": None, "split_ticks": 0, "d_min": 2.0}
    return {**g, **kw}


def test_the_verdict_allows_a_split_only_inside_a_partition_and_names_every_miss():
    """Kills: a verdict that ignores splits, one that allows them anywhere, a miss left unnamed."""
    assert verdict(_goals(), 1.0, None) == []
    assert verdict(_goals(last_split_s=80.0, split_ticks=6000), 1.0, (20.0, 80.0)) == []
    assert verdict(_goals(last_split_s=81.5, split_ticks=6000), 1.0, (20.0, 80.0)) != []
    assert verdict(_goals(last_split_s=0.5, split_ticks=5), 1.0, None) == ["graph split at 5 ticks, the last at 0.50 s"]
    bad = verdict(_goals(collisions=3, d_min=0.5, t_speed_s=None, max_abs_tau=3.0), 1.0, None)
    assert len(bad) == 3 and "collision" in bad[0] and "speed" in bad[1] and "tau" in bad[2], bad


def test_zflock_faults_rows_are_the_runs_of_the_scenarios_they_name(tmp_path):
    """Two rows (plain and robust, a 5 s radio partition of robots 10-14 on paper-free): each
    row's goals are ``zflock sim``'s of the study with that fault, the table says "met", and the
    robust row is the robust controller's. Kills: rows computed on the clean study, the
    controller not applied, a JSON that disagrees with the table."""
    out = tmp_path / "rows.json"
    r = zflock("faults", "--studies", "paper-free", "--levels", "radio partition 5 s", "--json", str(out), timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = json.loads(out.read_text())
    assert [(x["controller"], x["level"]) for x in rows] == [("plain", "radio partition 5 s, 5 of 15"), ("robust", "radio partition 5 s, 5 of 15")]
    lv = next(lv for lv in LEVELS if lv.name == rows[0]["level"])
    for row in rows:
        scn = load_scenario("paper-free")
        scn = lv.scenario(msgspec.structs.replace(scn, controller=msgspec.structs.replace(scn.controller, kind=row["controller"])))
        want = msgspec.to_builtins(simulate(scn).goals)
        assert row["goals"] == want, f"{row['controller']}: row {row['goals']}\nsim {want}"
        assert row["goals"]["split_ticks"] > 0 and row["verdict"] == [], row
    assert rows[0]["goals"] != rows[1]["goals"], "plain and robust rows are the same run"
    assert r.stdout.count("| met |") == 2 and "paper-free | robust | radio partition 5 s" in r.stdout, r.stdout


@pytest.mark.parametrize(
    "argv, needle",
    [(["--controllers", "fancy"], "--controllers"), (["--levels", "no-such-level"], "matches none"),
     (["--studies", "no-such-study"], "no-such-study"), (["--jobs", "0"], "--jobs")],
)
def test_zflock_faults_bad_arguments_exit_2_saying_why(argv, needle):
    r = zflock("faults", *argv, timeout=120)
    assert r.returncode == 2 and needle in r.stderr, (argv, r.returncode, r.stderr[-800:])


def test_a_radio_partition_scenario_round_trips_and_is_checked_against_the_flock():
    """Kills: partitions lost in the TOML, a group of robots the scenario lacks accepted."""
    from zflock.config import parse_scenario, to_toml
    from zflock.errors import ScenarioError

    scn = with_faults(load_scenario("paper-free"), ["partitions=[{robots=[1, 2], start_s=3.0, duration_s=4.0}]"])
    assert parse_scenario(to_toml(scn)) == scn and scn.faults.partitions[0].window_ns() == (3_000_000_000, 7_000_000_000)
    with pytest.raises(ScenarioError, match="partitions"):
        with_faults(load_scenario("paper-free"), ["partitions=[{robots=[99], start_s=0.0, duration_s=1.0}]"])


def _descendants(pid: int) -> set[int]:
    from zflock.tools.faults_real import _children

    found, todo = set(), [pid]
    while todo:
        kids = {c for c, _ in _children(todo.pop())}
        todo.extend(kids - found)
        found |= kids
    return found


def test_a_sigterm_to_zflock_faults_ends_its_distributed_run_and_prints_the_rows_so_far(tmp_path):
    """SIGTERM in the middle of a process row: the campaign stops that row's ``zflock run`` and
    every node under it, says how far it got, and exits 130. Kills: the default SIGTERM (the
    campaign dies at once and leaves 18 processes flying), an interrupt that waits for the row."""
    import os
    import signal
    import subprocess

    from helpers import CLI, until

    argv = [*CLI, "faults", "--processes", "--studies", "paper-free", "--controllers", "plain", "--levels", "recorder"]
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path, text=True)
    nodes: set[int] = set()
    try:
        # the row's robots are up: 15 agents (and world, recorder, router) under the campaign
        nodes = until(lambda: d if len(d := _descendants(p.pid)) >= 19 else None, 120, "the row's nodes", interval_s=0.2)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=90)
    finally:
        for pid in (p.pid, *nodes):  # a failing campaign must not leave its run flying after the test
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
        p.wait()
    assert p.returncode == 130, (argv, p.returncode, err[-2000:])
    assert "interrupted after 0 of 1 rows" in err and "interrupted" in out, (out[-1000:], err[-1000:])
    until(lambda: not any(_running(n) for n in nodes), 30, f"the row's nodes {sorted(nodes)} to end")


def _running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
