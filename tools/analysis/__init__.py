"""Offline analysis of a recording: ``replay`` (the recording as per-tick arrays), ``goals`` (the run's
goal tracker replayed), ``comm`` (communication statistics), ``report`` (what ``zflock analyze``
prints) and ``plots`` (figures; imported on demand, it is the only part needing matplotlib)."""

from zflock.tools.analysis.comm import comm_stats, comm_table
from zflock.tools.analysis.goals import goals, min_distances, tick_scenario
from zflock.tools.analysis.replay import Replay, load, seq_gaps
from zflock.tools.analysis.report import Analysis, analyze, compare_table, deltas, report

__all__ = [
    "Analysis",
    "Replay",
    "analyze",
    "comm_stats",
    "comm_table",
    "compare_table",
    "deltas",
    "goals",
    "load",
    "min_distances",
    "report",
    "seq_gaps",
    "tick_scenario",
]
