"""Sub-quadratic neighbour search: a sorted cell list, vectorised (no per-robot Python loop)."""

from __future__ import annotations

import numpy as np


def pairs_between(qa: np.ndarray, qb: np.ndarray, cutoff: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (a, b) with ||qa[a] - qb[b]|| < cutoff, sorted by (a, b).

    qa (Na, 2), qb (Nb, 2) -> ia (P,) int64, ib (P,) int64, r (P,) = np.hypot of qa[a] - qb[b].
    Cells of side ``cutoff``: only the 3x3 block around each query point is searched. Same-index
    pairs are included (callers that pass one set twice drop ``ia == ib``).
    """
    na, nb = qa.shape[0], qb.shape[0]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if na == 0 or nb == 0:
        return empty
    ca = np.floor(qa / cutoff).astype(np.int64)
    cb = np.floor(qb / cutoff).astype(np.int64)
    lo = np.minimum(ca.min(axis=0), cb.min(axis=0)) - 1
    ca -= lo
    cb -= lo
    width = int(max(ca[:, 1].max(), cb[:, 1].max())) + 2
    key_a = ca[:, 0] * width + ca[:, 1]
    key_b = cb[:, 0] * width + cb[:, 1]
    order = np.argsort(key_b, kind="stable")
    sorted_b = key_b[order]
    src_parts, dst_parts = [], []
    for dx in (-1, 0, 1):
        # The three cells (cx + dx, cy - 1 .. cy + 1) are one contiguous run of keys.
        base = key_a + dx * width
        start = np.searchsorted(sorted_b, base - 1, "left")
        count = np.searchsorted(sorted_b, base + 1, "right") - start
        total = int(count.sum())
        if total == 0:
            continue
        src = np.repeat(np.arange(na, dtype=np.int64), count)
        first = np.cumsum(count) - count  # where each query's run starts in the output
        idx = np.arange(total, dtype=np.int64) - np.repeat(first - start, count)
        src_parts.append(src)
        dst_parts.append(np.take(order, idx))
    if not src_parts:
        return empty
    ia = np.concatenate(src_parts)
    ib = np.concatenate(dst_parts)
    dx = np.take(qa[:, 0], ia) - np.take(qb[:, 0], ib)
    dy = np.take(qa[:, 1], ia) - np.take(qb[:, 1], ib)
    # Squared distances pre-filter cheaply; the margin is far above their rounding, so every
    # pair with hypot < cutoff survives and the exact test below decides.
    near = np.flatnonzero(dx * dx + dy * dy < cutoff * cutoff * (1.0 + 1e-9))
    ia, ib = np.take(ia, near), np.take(ib, near)
    r = np.hypot(np.take(dx, near), np.take(dy, near))
    keep = np.flatnonzero(r < cutoff)
    ia, ib, r = np.take(ia, keep), np.take(ib, keep), np.take(r, keep)
    sort = np.argsort(ia * nb + ib)  # keys are unique: no stable sort needed
    return np.take(ia, sort), np.take(ib, sort), np.take(r, sort)


def pairs_within(q: np.ndarray, cutoff: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unordered pairs i < j of one set closer than cutoff: q (N, 2) -> i (P,), j (P,), r (P,)."""
    i, j, r = pairs_between(q, q, cutoff)
    keep = i < j
    return i[keep], j[keep], r[keep]


def min_distance(q: np.ndarray, cutoff: float) -> float:
    """Minimum pairwise distance; exact. Searches within ``cutoff`` first, all pairs if none is that close."""
    n = q.shape[0]
    if n < 2:
        return float("inf")
    _, _, r = pairs_within(q, cutoff)
    if r.size:
        return float(r.min())
    best = float("inf")
    for start in range(0, n, 1024):  # rare: a flock spread wider than cutoff everywhere
        d = q[start : start + 1024, None, :] - q[None, :, :]
        dist = np.hypot(d[..., 0], d[..., 1])
        rows = np.arange(start, min(start + 1024, n))
        dist[rows - start, rows] = np.inf
        best = min(best, float(dist.min()))
    return best


def connected(n: int, src: np.ndarray, dst: np.ndarray) -> bool:
    """Is the undirected graph on n nodes with edges (src, dst) connected? Vectorised label propagation."""
    if n <= 1:
        return True
    if src.size == 0:
        return False
    label = np.arange(n)
    a = np.concatenate([src, dst])
    b = np.concatenate([dst, src])
    while True:
        # pointer jumping: each node takes the smallest label among itself and its neighbours
        new = label.copy()
        np.minimum.at(new, a, label[b])
        new = new[new]
        if np.array_equal(new, label):
            break
        label = new
    return bool((label == label[0]).all())
