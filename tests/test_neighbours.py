"""Cell-list neighbour search against brute force, and the connectivity check."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from zflock.world.neighbours import connected, min_distance, pairs_between, pairs_within

coords = st.floats(-50, 50, allow_nan=False)


def brute(qa: np.ndarray, qb: np.ndarray, cutoff: float):
    d = qa[:, None, :] - qb[None, :, :]
    r = np.hypot(d[..., 0], d[..., 1])
    ia, ib = np.nonzero(r < cutoff)  # row-major: sorted by (a, b)
    return ia, ib, r[ia, ib]


@settings(max_examples=200, deadline=None)
@given(
    qa=hnp.arrays(float, st.tuples(st.integers(0, 60), st.just(2)), elements=coords),
    qb=hnp.arrays(float, st.tuples(st.integers(0, 60), st.just(2)), elements=coords),
    cutoff=st.floats(0.1, 40.0),
)
def test_pairs_between_equals_brute_force(qa, qb, cutoff):
    got = pairs_between(qa, qb, cutoff)
    want = brute(qa, qb, cutoff)
    for g, w, name in zip(got, want, ("ia", "ib", "r")):
        assert np.array_equal(g, w), f"cutoff={cutoff} Na={len(qa)} Nb={len(qb)}: {name} differs"


@settings(max_examples=100, deadline=None)
@given(q=hnp.arrays(float, st.tuples(st.integers(0, 40), st.just(2)), elements=st.sampled_from([0.0, 1.0, 2.5, -3.0, 7.25])), cutoff=st.floats(0.5, 6.0))
def test_pairs_between_on_lattice_and_duplicate_points(q, cutoff):
    """Points exactly on cell borders and exact duplicates (distance 0) are found like brute force."""
    got = pairs_between(q, q, cutoff)
    want = brute(q, q, cutoff)
    assert all(np.array_equal(g, w) for g, w in zip(got, want)), f"cutoff={cutoff} q={q.tolist()}"


@settings(max_examples=100, deadline=None)
@given(q=hnp.arrays(float, st.tuples(st.integers(0, 50), st.just(2)), elements=coords), cutoff=st.floats(0.1, 20.0))
def test_pairs_within_and_min_distance(q, cutoff):
    i, j, r = pairs_within(q, cutoff)
    ia, ib, rb = brute(q, q, cutoff)
    keep = ia < ib
    assert np.array_equal(i, ia[keep]) and np.array_equal(j, ib[keep]) and np.array_equal(r, rb[keep])
    d = q[:, None, :] - q[None, :, :]
    full = np.hypot(d[..., 0], d[..., 1])
    np.fill_diagonal(full, np.inf)
    expect = float(full.min()) if len(q) > 1 else float("inf")
    assert min_distance(q, cutoff) == expect, f"cutoff={cutoff} n={len(q)}: exact minimum (incl. the all-pairs fallback)"


def _components_reference(n: int, src: np.ndarray, dst: np.ndarray) -> int:
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in zip(src.tolist(), dst.tolist()):
        parent[find(a)] = find(b)
    return len({find(a) for a in range(n)})


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 40), data=st.data())
def test_connected_equals_union_find(n, data):
    e = data.draw(st.integers(0, 3 * n))
    src = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=e, max_size=e)), dtype=np.int64)
    dst = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=e, max_size=e)), dtype=np.int64)
    assert connected(n, src, dst) == (_components_reference(n, src, dst) == 1), f"n={n} edges={list(zip(src, dst))}"


def test_connected_simple_graphs():
    path = np.arange(99)
    assert connected(100, path, path + 1), "a long path is connected"
    assert connected(100, path[::-1] + 1, path[::-1]), "direction does not matter"
    assert not connected(100, np.delete(path, 50), np.delete(path, 50) + 1), "a path with one edge cut is not"
    assert connected(1, np.zeros(0, np.int64), np.zeros(0, np.int64)) and not connected(2, np.zeros(0, np.int64), np.zeros(0, np.int64))
