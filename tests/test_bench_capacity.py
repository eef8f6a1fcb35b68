"""The realtime capacity search of ``bench.capacity``: which flock sizes it tries, what it reports."""

from __future__ import annotations

from pathlib import Path

import pytest

from zflock.tools.bench import capacity


@pytest.mark.parametrize("limit, best, tried", [
    (0, 0, [10]), (10, 10, [10, 20, 15]), (24, 20, [10, 20, 30, 25]), (25, 25, [10, 20, 30, 25]), (80, 80, list(capacity.LADDER)),
])
def test_the_capacity_search_climbs_the_ladder_then_tries_halfway_back(limit, best, tried):
    """A fake machine that meets every deadline up to ``limit`` robots. Kills: a search that stops
    at the rung below (no halfway try), one that reports a size that missed, or one that goes on
    after a miss."""
    rows: list = []

    def measure(scn, folder):
        return (1.0 if scn.robots <= limit else 0.9), 1.0

    got = capacity._largest_met("fake", measure, 50.0, 1.0, Path("/nonexistent"), rows)
    sizes = [int(r[0].split(",")[1].split()[0]) for r in rows]
    assert (got, sizes) == (best, tried), f"limit {limit}: best {got}, tried {sizes}"
