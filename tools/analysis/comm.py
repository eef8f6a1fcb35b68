"""Communication of a distributed run from its recording: states sent, received and lost per robot
pair, age at receive and staleness at use; per link (sender -> receiver) what the radio did — loss
and its bursts, delay, reordering, duplication — measured beside what the scenario's ``[faults]``
injected.

Measured from the rx logs alone (each robot lists the states it took in, in delivery order, with
their age at delivery): a *reordered* delivery has a lower sender tick than an earlier delivery
on its link (share of deliveries); a *duplicate* repeats an earlier delivery's (sender tick, age)
(share of the distinct states delivered); a lockstep delivery
is *late* by (receiver's tick - sender's tick - 1) ticks (0: in time for the next command); a
*burst* is a run of consecutive lost states of a link.
"""

from __future__ import annotations

import msgspec
import numpy as np

from zflock import faults
from zflock.tools.analysis.goals import tick_scenario
from zflock.tools.analysis.replay import BLOCK_VALUES, Replay

LINK_KEYS = ("burst_mean", "reorder_rate", "duplicate_rate")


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
    links = LinkStats(rp, expected, lost)
    pairs = [
        {"receiver": int(i), "sender": int(j), "received": int(recv_p[i, j]), "expected": int(exp_p[i, j]), "lost": int(lost_p[i, j]), **links.pair(i, j)}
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
        **{k: v for k, v in links.summary(np.ones((n, n), dtype=bool)).items() if k in LINK_KEYS},
        "late_ticks": _stats(links.late_all),
        "faults": links.faults(),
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
    return "\n".join(lines + link_lines(c))


def _num(v: float | None, fmt: str = ".3g") -> str:
    return "-" if v is None else format(v, fmt)


def link_lines(c: dict) -> list[str]:
    """The radio per link: reordering, duplication, bursts, lateness; injected beside measured."""
    late = c.get("late_ticks", {"count": 0})
    out = [
        f"  links: reordered {100 * c['reorder_rate']:.2f} %, duplicated {100 * c['duplicate_rate']:.2f} % of deliveries; "
        f"mean loss burst {_num(c['burst_mean'])} states" + (f"; late (ticks) mean {late['mean']:.3g} max {late['max']:.3g}" if late["count"] else "")
    ]
    f = c.get("faults")
    if f is None:
        return out
    inj, got = f["injected"], f["faulted"]
    unit = inj["delay_unit"]
    where = "every link" if not (inj["receivers"] or inj["senders"]) else f"receivers {inj['receivers'] or 'all'} <- senders {inj['senders'] or 'all'}"
    out.append(f"  faults injected -> measured on {got['links']} links ({where}):")
    rows = [
        ("loss", inj["loss"], got["loss_rate"], ""), ("mean loss burst", inj["burst_mean"], got["burst_mean"], " states"),
        ("delay", inj["delay_mean"], f["delay_measured"], f" {unit}" + (" (age at delivery)" if unit == "ms" else " (late)")),
        ("reordered", inj["reorder"], got["reorder_rate"], ""), ("duplicated", inj["duplicate"], got["duplicate_rate"], ""),
    ]
    out += [f"    {name:<16} {_num(a, '.4g'):>9} -> {_num(b, '.4g'):<9}{u}" for name, a, b, u in rows]
    for p in inj.get("partitions", []):  # measured loss above includes what they cut
        out.append(f"    radio partition  robots {p['robots']} cut off over [{p['start_s']:g}, {p['start_s'] + p['duration_s']:g}) s")
    return out


class LinkStats:
    """What each link (receiver i <- sender j, arrays [i, j]) delivered, lost and when."""

    def __init__(self, rp: Replay, expected: np.ndarray, lost: np.ndarray) -> None:
        n = self.n = rp.n
        nn = n * n
        self.scn, self.mode = rp.scn, rp.rec.info.mode
        self.exp = np.bincount(expected % nn, minlength=nn).reshape(n, n)
        self.lost = np.bincount(lost % nn, minlength=nn).reshape(n, n)
        link_e, t_e = expected % nn, expected // nn
        order = np.lexsort((t_e, link_e))
        flag, le = np.isin(expected, lost, assume_unique=True)[order], link_e[order]
        start = flag & ~np.concatenate([[False], flag[:-1] & (le[1:] == le[:-1])])
        self.runs = np.bincount(le[start], minlength=nn).reshape(n, n)

        link = rp.rx_recv * n + rp.rx_sender
        st, age = rp.rx_sender_tick, rp.rx_age_ns
        self.deliveries = np.bincount(link, minlength=nn).reshape(n, n)
        by = np.argsort(link, kind="stable")  # per link, in delivery order
        v = link[by] * (int(st.max(initial=0)) + 2) + st[by]
        before = np.maximum.accumulate(np.concatenate([[-1], v[:-1]]))
        self.reordered = np.bincount(link[by][v < before], minlength=nn).reshape(n, n)
        o = np.lexsort((age, st, link))
        same = (link[o][1:] == link[o][:-1]) & (st[o][1:] == st[o][:-1]) & (age[o][1:] == age[o][:-1])
        self.duplicated = np.bincount(link[o][1:][same], minlength=nn).reshape(n, n)
        ms = age * 1e-6
        self.age_sum = np.bincount(link, weights=ms, minlength=nn).reshape(n, n)
        self.age_sq = np.bincount(link, weights=ms * ms, minlength=nn).reshape(n, n)
        self.late_all = np.zeros(0, np.int64)
        self.late_sum = None
        ticks = rp.rx_recv_tick if self.mode == "lockstep" and link.size else None
        if ticks is not None:
            self.late_all = np.maximum(ticks - st - 1, 0)
            self.late_sum = np.bincount(link, weights=self.late_all, minlength=nn).reshape(n, n)

    def pair(self, i: int, j: int) -> dict:
        d = int(self.deliveries[i, j])
        out = {"deliveries": d, "reordered": int(self.reordered[i, j]), "duplicated": int(self.duplicated[i, j]), "loss_runs": int(self.runs[i, j])}
        if d:
            mean = self.age_sum[i, j] / d
            out["age_ms_mean"] = float(mean)
            out["age_ms_sd"] = float(np.sqrt(max(self.age_sq[i, j] / d - mean * mean, 0.0)))
            if self.late_sum is not None:
                out["late_ticks_mean"] = float(self.late_sum[i, j] / d)
        return out

    def summary(self, mask: np.ndarray) -> dict:
        """Totals and rates over the links in ``mask`` (n, n)."""

        def total(a: np.ndarray) -> float:
            return float(a[mask].sum())

        d, e, lost, runs = total(self.deliveries), total(self.exp), total(self.lost), total(self.runs)
        out = {
            "links": int((mask & ((self.exp > 0) | (self.deliveries > 0))).sum()),
            "expected": int(e), "lost": int(lost), "loss_rate": lost / e if e else 0.0,
            "burst_mean": lost / runs if runs else None,
            "deliveries": int(d),
            "reorder_rate": total(self.reordered) / d if d else 0.0,
            # of the distinct states delivered, the share delivered twice (the injected probability)
            "duplicate_rate": total(self.duplicated) / (d - total(self.duplicated)) if d else 0.0,
            "age_ms_mean": total(self.age_sum) / d if d else None,
            "late_ticks_mean": total(self.late_sum) / d if d and self.late_sum is not None else None,
        }
        return out

    def faults(self) -> dict | None:
        """Injected (the recording's scenario) beside measured, on the faulted links and on the others."""
        f = self.scn.faults
        if f is None:
            return None
        lv = faults.levels(f, self.mode)
        n = self.n
        on = np.array([[i != j and faults.applies(f, i, j) for j in range(n)] for i in range(n)], dtype=bool)
        lock = self.mode == "lockstep"
        injected = {
            "loss": faults.stationary_loss(lv), "burst_mean": faults.mean_burst(lv),
            "delay_mean": faults.mean_delay(lv) if lock else f.delay_ms + f.jitter_ms / 2, "delay_unit": "ticks" if lock else "ms",
            "reorder": f.reorder, "duplicate": f.duplicate, "receivers": list(f.receivers), "senders": list(f.senders),
            "partitions": [msgspec.to_builtins(p) for p in f.partitions],
        }
        faulted = self.summary(on)
        clean = self.summary(~on & ~np.eye(n, dtype=bool))
        delay = faulted["late_ticks_mean"] if lock else faulted["age_ms_mean"]  # realtime: the delay counts from the sending
        return {"injected": injected, "faulted": faulted, "clean": clean if clean["links"] else None, "delay_measured": delay}
