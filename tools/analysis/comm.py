"""Communication of a distributed run from its recording: states sent, received and lost per robot
pair, age at receive and staleness at use."""

from __future__ import annotations

import numpy as np

from zflock.tools.analysis.goals import tick_scenario
from zflock.tools.analysis.replay import BLOCK_VALUES, Replay


def _stats(values: np.ndarray, scale: float = 1.0) -> dict[str, float | int]:
    if values.size == 0:
        return {"count": 0}
    v = values.astype(float) * scale
    p50, p95, p99 = np.percentile(v, [50, 95, 99])
    return {"count": int(v.size), "mean": float(v.mean()), "p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(v.max())}


def comm_stats(rp: Replay) -> dict | None:
    """Messages sent/received/lost per robot pair, age at receive, staleness at use; None without state/rx channels.

    A state of robot j at tick t is *expected* at robot i != j when i is within R of j at tick t
    (true positions) and i logged a later tick (it was still computing); it is *lost* when no RxLog
    of i lists (j, t).
    """
    if rp.state_tick.size == 0 and rp.rx_tick.size == 0:
        return None
    n, R = rp.n, rp.scn.params.R
    nn = np.int64(n * n)
    sent = np.bincount(rp.state_id, minlength=n)
    last_rx = np.full(n, -1, dtype=np.int64)
    np.maximum.at(last_rx, rp.rx_id, rp.rx_tick)
    received = np.unique((rp.rx_sender_tick * n + rp.rx_recv) * n + rp.rx_sender)

    pos = np.minimum(np.searchsorted(rp.ticks, rp.state_tick), rp.ticks.size - 1)
    on_timeline = rp.ticks[pos] == rp.state_tick
    s_tick, s_id, s_pos = rp.state_tick[on_timeline], rp.state_id[on_timeline], pos[on_timeline]
    expected_parts = []
    step = max(1, BLOCK_VALUES // max(n, 1))
    for a in range(0, s_tick.size, step):
        t, j, k = s_tick[a : a + step], s_id[a : a + step], s_pos[a : a + step]
        d = np.hypot(rp.x[k] - rp.x[k, j][:, None], rp.y[k] - rp.y[k, j][:, None])  # (B, N) receivers
        ok = (d < R) & (last_rx[None, :] > t[:, None])
        ok[np.arange(j.size), j] = False
        b, i = np.nonzero(ok)  # NaN distances (absent robots) compare False
        expected_parts.append((t[b] * n + i) * n + j[b])
    expected = np.unique(np.concatenate(expected_parts)) if expected_parts else np.zeros(0, np.int64)
    lost = expected[~np.isin(expected, received, assume_unique=True)]

    def per_pair(codes: np.ndarray) -> np.ndarray:
        return np.bincount(codes % nn, minlength=int(nn)).reshape(n, n)  # [receiver, sender]

    exp_p, lost_p, recv_p = per_pair(expected), per_pair(lost), per_pair(received)
    pairs = [
        {"receiver": int(i), "sender": int(j), "received": int(recv_p[i, j]), "expected": int(exp_p[i, j]), "lost": int(lost_p[i, j])}
        for i, j in zip(*np.nonzero((exp_p > 0) | (recv_p > 0)), strict=True)
    ]
    per_robot = [
        {"id": i, "sent": int(sent[i]), "received": int(recv_p[i].sum()), "expected": int(exp_p[i].sum()), "lost": int(lost_p[i].sum())}
        for i in range(n)
    ]
    dt = tick_scenario(rp).timing.dt
    return {
        "sent": int(sent.sum()),
        "received": int(received.size),
        "expected": int(expected.size),
        "lost": int(lost.size),
        "loss_rate": float(lost.size / expected.size) if expected.size else 0.0,
        "age_ms": _stats(rp.rx_age_ns, 1e-6),
        "staleness_ticks": _stats(rp.staleness),
        "staleness_ms": _stats(rp.staleness, dt * 1e3),
        "per_robot": per_robot,
        "pairs": pairs,
    }


def comm_table(c: dict) -> str:
    lines = [
        (
            f"communication: {c['sent']} states sent, {c['received']} received, "
            f"{c['lost']} lost of {c['expected']} expected within range ({100 * c['loss_rate']:.2f} %)"
        ),
        f"  {'robot':>5} {'sent':>8} {'received':>9} {'expected':>9} {'lost':>6} {'loss %':>7}",
    ]
    for r in c["per_robot"]:
        rate = 100 * r["lost"] / r["expected"] if r["expected"] else 0.0
        lines.append(f"  {r['id']:>5} {r['sent']:>8} {r['received']:>9} {r['expected']:>9} {r['lost']:>6} {rate:>7.2f}")
    worst = sorted((p for p in c["pairs"] if p["lost"]), key=lambda p: -p["lost"])[:5]
    if worst:
        lines.append("  most lost: " + ", ".join(f"{p['sender']}->{p['receiver']} {p['lost']}/{p['expected']}" for p in worst))
    for label, key, unit in (("age at receive", "age_ms", "ms"), ("staleness at use", "staleness_ticks", "ticks")):
        s = c[key]
        if s["count"]:
            lines.append(f"  {label} ({unit}): p50 {s['p50']:.3g}  p95 {s['p95']:.3g}  p99 {s['p99']:.3g}  max {s['max']:.3g}  (n = {s['count']})")
    return "\n".join(lines)
