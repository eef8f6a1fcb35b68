"""Radio faults on the messages a robot receives: pure, seeded models of a lossy, late, reordering and
duplicating link (the ``[faults]`` table of a scenario, ``config.Faults``).

One ``Link`` per (receiver, sender). Every draw is keyed, not streamed: the draw of fault kind
``kind`` for the message of tick ``t`` on link (receiver, sender) is a hash of (seed, kind,
receiver, sender, t) (``unit``, a SplitMix64 finaliser), so a message's fate depends on nothing but
its identity. A run repeats draw for draw however the processes were scheduled and whichever other
states a robot's cell subscriptions happened to let in, a new link or another level of one kind
leaves every other draw as it was, and ``world.sim`` computes the very same fates for all pairs at
once (``units``, the numpy twin, bit for bit). No I/O, no clock: the caller passes ``now`` in its
own unit (lockstep: ticks, realtime: wall ns) and takes what is due.

A **radio partition** (``[[faults.partitions]]``) cuts every link between a group of robots and the
rest for a window of simulated time: a state whose ``t_ns`` is in the window is lost on those
links (both ways), before any other fault. It is a field partition: robots lose each other, not
their bodies (the world's odometry and command links stay up); a cut of the whole network,
world link included, is what the namespace tests make with nftables.

Per message, in this order:

- loss: independent with probability ``loss``, and burst loss (Gilbert–Elliott): a two-state
  chain stepped once per tick of the sender's states, lost with ``loss_bad`` in the bad state and
  ``loss_good`` in the good one. The chain starts afresh from its stationary distribution every
  ``BLOCK`` ticks (so a link seen first at tick t costs at most ``BLOCK`` steps, not t), so every
  message's loss probability is ``stationary_loss``; a burst is cut at a block's edge, which
  at ``BLOCK`` = 1024 ticks shortens the mean burst by a negligible share;
- delay: ``delay`` plus a uniform integer jitter in ``[0, jitter]``, counted from the message's
  arrival, or from its sending where the caller knows it (never due before it arrived);
- reordering: with probability ``reorder`` a message, once due, is held back until the next
  later-offered message of its link has been delivered (it then comes right behind it), or
  ``hold`` after its due time if none comes;
- duplication: with probability ``duplicate`` it is delivered twice, the copy right behind it.
"""

from __future__ import annotations

import bisect
import heapq
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Generic, NamedTuple, TypeVar

import msgspec
import numpy as np
from msgspec import Meta, Struct

from zflock.errors import ScenarioError

M = TypeVar("M")
S = TypeVar("S")

# Every float has bounds, so NaN and inf fail validation too (NaN passes no Meta bound).
Probability = Annotated[float, Meta(ge=0, le=1)]
Ticks = Annotated[int, Meta(ge=0, le=10_000)]  # a lockstep delay
Millis = Annotated[float, Meta(ge=0, le=60_000)]  # a realtime delay [wall ms]


class Partition(Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """One ``[[faults.partitions]]`` entry: ``robots`` lose every other robot (and they them) over
    [start_s, start_s + duration_s) of simulated time, by the states' ``t_ns``."""

    robots: Annotated[list[Annotated[int, Meta(ge=0, le=1_000_000)]], Meta(min_length=1)]
    start_s: Annotated[float, Meta(ge=0, le=1e9)]
    duration_s: Annotated[float, Meta(gt=0, le=1e9)]

    def window_ns(self) -> tuple[int, int]:
        return round(self.start_s * 1e9), round((self.start_s + self.duration_s) * 1e9)


class Faults(Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """A scenario's ``[faults]`` table: radio faults on the states each robot receives (default: none).

    Seeded per link (receiver, sender) and per kind, applied before the robot's inbox sees a state.
    Delays are ticks in lockstep (``*_ticks``) and wall milliseconds from the sending in realtime
    (``*_ms``); a delay of the other mode is refused. ``receivers`` / ``senders`` limit the faults
    to the links into / from those robots (empty: all).
    """

    loss: Probability = 0.0  # independent loss per message
    burst_p_good_bad: Probability = 0.0  # Gilbert–Elliott, per message: good -> bad
    burst_p_bad_good: Annotated[float, Meta(gt=0, le=1)] = 1.0  # bad -> good
    burst_loss_bad: Probability = 1.0  # loss in the bad state
    burst_loss_good: Probability = 0.0  # loss in the good state
    delay_ticks: Ticks = 0  # lockstep: a state of tick t is in time for command t + 1 + delay (+ jitter)
    jitter_ticks: Ticks = 0  # uniform in [0, jitter_ticks]
    delay_ms: Millis = 0.0  # realtime: delivered this long (+ jitter) after it was sent
    jitter_ms: Millis = 0.0  # uniform in [0, jitter_ms]
    reorder: Probability = 0.0  # held back behind the link's next message ...
    reorder_hold_ticks: Annotated[int, Meta(ge=1, le=10_000)] = 2  # ... at most this long (lockstep)
    reorder_hold_ms: Annotated[float, Meta(gt=0, le=60_000)] = 100.0  # (realtime)
    duplicate: Probability = 0.0  # delivered twice
    receivers: list[Annotated[int, Meta(ge=0, le=1_000_000)]] = []
    senders: list[Annotated[int, Meta(ge=0, le=1_000_000)]] = []
    partitions: list[Partition] = []  # radio partitions, whatever receivers / senders say

    def check(self, mode: str, robots: int) -> None:
        """ValueError for a delay of the other timing mode or a robot id the scenario lacks."""
        unit, other = ("ticks", "ms") if mode == "lockstep" else ("ms", "ticks")
        for kind in ("delay", "jitter"):
            if getattr(self, f"{kind}_{other}"):
                raise ValueError(f"faults.{kind}_{other} is for the other timing mode; in {mode} use faults.{kind}_{unit}")
        for name in ("receivers", "senders"):
            bad = [i for i in getattr(self, name) if i >= robots]
            if bad:
                raise ValueError(f"faults.{name}: {bad} are not robot ids (0..{robots - 1})")
        for k, part in enumerate(self.partitions):
            bad = [i for i in part.robots if i >= robots]
            if bad:
                raise ValueError(f"faults.partitions[{k}].robots: {bad} are not robot ids (0..{robots - 1})")
            if len(set(part.robots)) >= robots:
                raise ValueError(f"faults.partitions[{k}].robots: every robot is in the group; nobody is cut off")


def with_faults(scn: S, settings: list[str]) -> S:
    """A scenario with ``--fault KEY=VALUE`` settings (a TOML value each: ``loss=0.3``, ``senders=[1, 2]``)
    applied to its ``[faults]``, validated like a file (``config.with_faults``)."""
    if not settings:
        return scn
    tree = msgspec.to_builtins(scn)
    faults = tree.get("faults") or {}
    for item in settings:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise ScenarioError(f"--fault {item!r}: expected KEY=VALUE, e.g. loss=0.3")
        try:
            faults[key.strip()] = msgspec.toml.decode(f"v = {value.strip()}")["v"]
        except msgspec.DecodeError as exc:
            raise ScenarioError(f"--fault {item!r}: {value!r} is not a TOML value ({exc})") from exc
    tree["faults"] = faults
    try:
        return msgspec.convert(tree, type(scn))
    except (msgspec.ValidationError, ValueError) as exc:
        raise ScenarioError(f"--fault: {exc}") from exc


@dataclass(frozen=True)
class Levels:
    """What a link does to its messages; times in the caller's unit (ticks or ns)."""

    loss: float = 0.0
    p_good_bad: float = 0.0  # Gilbert–Elliott: per message, good -> bad
    p_bad_good: float = 1.0  # bad -> good (mean stay in bad: 1 / p_bad_good messages)
    loss_bad: float = 1.0
    loss_good: float = 0.0
    delay: int = 0
    jitter: int = 0
    reorder: float = 0.0
    hold: int = 1  # a reordered message waits at most this long (after its due time) to be overtaken
    duplicate: float = 0.0

    @property
    def bad_share(self) -> float:
        """Stationary probability of the bad state: p_good_bad / (p_good_bad + p_bad_good)."""
        total = self.p_good_bad + self.p_bad_good
        return self.p_good_bad / total if total else 0.0

    @property
    def burst(self) -> bool:
        return (self.p_good_bad > 0 and self.loss_bad > 0) or self.loss_good > 0

    @property
    def active(self) -> bool:
        return bool(self.loss or self.burst or self.delay or self.jitter or self.reorder or self.duplicate)


def levels(f: Faults, mode: str) -> Levels:
    """A scenario's ``[faults]`` in the radio's unit: ticks in lockstep, wall ns in realtime."""
    lock = mode != "realtime"
    ns = 1_000_000  # per ms
    return Levels(
        loss=f.loss, p_good_bad=f.burst_p_good_bad, p_bad_good=f.burst_p_bad_good, loss_bad=f.burst_loss_bad,
        loss_good=f.burst_loss_good, reorder=f.reorder, duplicate=f.duplicate,
        delay=f.delay_ticks if lock else round(f.delay_ms * ns),
        jitter=f.jitter_ticks if lock else round(f.jitter_ms * ns),
        hold=f.reorder_hold_ticks if lock else round(f.reorder_hold_ms * ns),
    )


def applies(f: Faults, receiver: int, sender: int) -> bool:
    """Is the link ``sender -> receiver`` one the faults are on?"""
    return (not f.receivers or receiver in f.receivers) and (not f.senders or sender in f.senders)


def stationary_loss(lv: Levels) -> float:
    """The long-run share of lost messages: independent loss and the chain's stationary loss together."""
    b = lv.bad_share
    ge = b * lv.loss_bad + (1 - b) * lv.loss_good if lv.burst else 0.0
    return 1 - (1 - lv.loss) * (1 - ge)


def mean_burst(lv: Levels) -> float | None:
    """Expected length of a run of consecutive losses, where it has a closed form (else None).

    Independent loss alone: 1 / (1 - loss). Gilbert–Elliott alone with loss_bad = 1, loss_good = 0:
    a run is a stay in the bad state, 1 / p_bad_good.
    """
    if not lv.burst:
        return 1 / (1 - lv.loss) if 0 < lv.loss < 1 else None
    if lv.loss == 0 and lv.loss_bad == 1 and lv.loss_good == 0:
        return 1 / lv.p_bad_good
    return None


def mean_delay(lv: Levels) -> float:
    return lv.delay + lv.jitter / 2


KINDS = ("loss", "burst_init", "burst_loss", "burst_step", "delay", "reorder", "duplicate")
BLOCK = 1024  # the burst chain starts afresh (stationary) at every multiple of this many ticks

_M64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


def _mix(z: int) -> int:
    """SplitMix64's finaliser: a bijection of 64-bit integers that scatters every input bit."""
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def prefix(seed: int, kind: str, receiver: int, sender: int) -> int:
    """The key of one link's draws of one kind; ``unit(prefix, tick)`` is the draw for a tick."""
    z = _mix((int(seed) & _M64) ^ _GOLDEN)
    for v in (KINDS.index(kind), int(receiver), int(sender)):
        z = _mix((z + v * _GOLDEN + 1) & _M64)
    return z


def unit(key: int, tick: int) -> float:
    """Uniform on [0, 1) with 53 random bits, for message ``tick`` of the link and kind ``key``."""
    return (_mix((key + tick * _GOLDEN) & _M64) >> 11) * 2.0**-53


def units(keys: np.ndarray, tick: int) -> np.ndarray:
    """``unit`` for an array of keys (uint64) at one tick, bit for bit (numpy's uint64 wraps as & _M64 does)."""
    with np.errstate(over="ignore"):
        z = keys + np.uint64((tick * _GOLDEN) & _M64)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53


def jitter_of(u: float | np.ndarray, jitter: int) -> int | np.ndarray:
    """A uniform integer in [0, jitter] from a unit draw (``u * (jitter + 1)``, rounded down)."""
    return np.floor(np.asarray(u) * (jitter + 1)).astype(np.int64) if isinstance(u, np.ndarray) else int(u * (jitter + 1))


class Fate(NamedTuple):
    """What the radio decided for one offered message (for counters)."""

    lost: bool
    delay: int = 0
    held: bool = False
    copies: int = 1
    cut: bool = False  # lost to a radio partition


class Link(Generic[M]):
    """One sender's messages into one receiver: ``offer`` each as it arrives, take ``due`` ones."""

    def __init__(self, lv: Levels, seed: int, receiver: int, sender: int) -> None:
        self.lv = lv
        self.key = {k: prefix(seed, k, receiver, sender) for k in KINDS}
        self.chain: tuple[int, bool] | None = None  # (tick, bad at that tick) of the burst chain
        self.pending: list[tuple[int, int, M, bool, int]] = []  # heap of (due, seq, msg, held, copies)
        self.held: list[tuple[int, int, M, bool, int]] = []  # due, reordered: waiting to be overtaken
        self.seq = 0

    def bad_at(self, tick: int) -> bool:
        """The burst chain's state at message ``tick``: from the start of its block (a stationary
        draw keyed by that tick), stepped once per tick (``burst_step`` keyed by the tick left)."""
        lv, key = self.lv, self.key
        start = tick - tick % BLOCK
        if self.chain is None or not start <= self.chain[0] <= tick:
            self.chain = (start, unit(key["burst_init"], start) < lv.bad_share)
        t, bad = self.chain
        step = key["burst_step"]
        while t < tick:
            r = unit(step, t)
            bad = r >= lv.p_bad_good if bad else r < lv.p_good_bad
            t += 1
        self.chain = (t, bad)
        return bad

    def lost(self, tick: int) -> bool:
        lv = self.lv
        lost = bool(lv.loss) and unit(self.key["loss"], tick) < lv.loss
        if lv.burst:
            p = lv.loss_bad if self.bad_at(tick) else lv.loss_good
            lost = (bool(p) and unit(self.key["burst_loss"], tick) < p) or lost
        return lost

    def offer(self, msg: M, now: int, tick: int, since: int | None = None) -> Fate:
        """``msg``, the sender's message of ``tick``, arrives at ``now``: lost, or queued for delivery
        ``delay`` after ``now``, or after ``since`` (its sending) if given, but never before ``now``."""
        if self.lost(tick):
            return Fate(lost=True)
        lv, key = self.lv, self.key
        d = lv.delay + (jitter_of(unit(key["delay"], tick), lv.jitter) if lv.jitter else 0)
        held = bool(lv.reorder) and unit(key["reorder"], tick) < lv.reorder
        copies = 2 if lv.duplicate and unit(key["duplicate"], tick) < lv.duplicate else 1
        self.seq += 1
        due = now + d if since is None else max(now, min(since, now) + d)  # a sending time ahead of ours counts as now
        heapq.heappush(self.pending, (due, self.seq, msg, held, copies))
        return Fate(lost=False, delay=d, held=held, copies=copies)

    @property
    def busy(self) -> bool:
        return bool(self.pending or self.held)

    def due(self, now: int) -> list[tuple[M, int]]:
        """Every message delivered by ``now``, in delivery order, with its delivery time."""
        out: list[tuple[M, int]] = []
        hold = self.lv.hold
        while self.pending and self.pending[0][0] <= now:
            e = heapq.heappop(self.pending)
            at, seq = e[0], e[1]
            if e[3]:
                self.held.append(e)
                continue
            self._release(lambda h, at=at: h[0] + hold < at, lambda h: h[0] + hold, out)  # expired before it came
            out += [(e[2], at)] * e[4]
            self._release(lambda h, seq=seq: h[1] < seq, lambda _h, at=at: at, out)  # overtaken: right behind it
        self._release(lambda h: h[0] + hold <= now, lambda h: h[0] + hold, out)
        return out

    def _release(self, which: Callable, when: Callable, out: list[tuple[M, int]]) -> None:
        if not self.held:
            return
        go = [h for h in self.held if which(h)]
        if go:
            self.held = [h for h in self.held if not which(h)]
            for h in sorted(go, key=lambda h: (when(h), h[1])):
                out += [(h[2], when(h))] * h[4]


class Radio(Generic[M]):
    """What one receiving robot's radio does: a ``Link`` per sender, made on its first message.

    ``applies(sender)`` says which links the faults are on; the others deliver as they arrive.
    ``cuts``: the radio partitions, as (group, start_ns, end_ns), that lose this receiver's states.
    """

    def __init__(
        self, lv: Levels, seed: int, receiver: int, applies: Callable[[int], bool] | None = None,
        cuts: tuple[tuple[frozenset[int], int, int], ...] = (),
    ) -> None:
        self.lv = lv
        self.seed = seed
        self.receiver = receiver
        self.applies = applies or (lambda _s: True)
        self.cuts = cuts
        self.links: dict[int, Link[M]] = {}
        self.order: list[int] = []  # senders, ascending: deliveries come out in one order whatever arrived first

    def link(self, sender: int) -> Link[M]:
        ln = self.links.get(sender)
        if ln is None:
            lv = self.lv if self.applies(sender) else Levels()
            ln = self.links[sender] = Link(lv, self.seed, self.receiver, sender)
            bisect.insort(self.order, sender)
        return ln

    def cut(self, sender: int, t_ns: int) -> bool:
        """Is the link from ``sender`` cut by a partition at ``t_ns``?"""
        me = self.receiver
        return any(lo <= t_ns < hi and ((me in g) != (sender in g)) for g, lo, hi in self.cuts)

    def offer(self, sender: int, msg: M, now: int, tick: int, since: int | None = None, t_ns: int | None = None) -> Fate:
        if t_ns is not None and self.cuts and self.cut(sender, t_ns):
            return Fate(lost=True, cut=True)
        return self.link(sender).offer(msg, now, tick, since)

    def due(self, now: int) -> list[tuple[M, int]]:
        out: list[tuple[M, int]] = []
        for s in self.order:
            ln = self.links[s]
            if ln.busy:
                out += ln.due(now)
        return out


def cuts_of(f: Faults) -> tuple[tuple[frozenset[int], int, int], ...]:
    """The partitions of ``f`` as ``Radio`` takes them (every one: a group cuts receivers in it and out of it)."""
    return tuple((frozenset(p.robots), *p.window_ns()) for p in f.partitions)
