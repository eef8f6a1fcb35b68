"""The radio's fault models (``zflock.faults``) and what the lockstep inbox makes of late states.

Pure and seeded: each statistical check draws enough messages that its tolerance (4 standard
errors, computed from the sample count and put in the message) is tight, and repeats exactly.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from zflock import faults, protocol
from zflock.agent.inbox import LockstepInbox, Screen
from zflock.config import load_scenario
from zflock.faults import Levels, Link, Radio, mean_burst, stationary_loss
from zflock.nodes.runner import Drops

N = 20_000


def _run(lv: Levels, n: int = N, seed: int = 7, receiver: int = 1, sender: int = 2, step: int = 1) -> tuple[list, list[tuple[int, int]]]:
    """Offer messages 0..n-1 at times 0, step, 2 step ...; (fates, deliveries (msg, at)) draining at every time."""
    ln: Link[int] = Link(lv, seed, receiver, sender)
    fates, out = [], []
    for m in range(n):
        fates.append(ln.offer(m, m * step, m))
        out += ln.due(m * step)
    out += ln.due(10**12)
    return fates, out


def _tol(p: float, n: int) -> float:
    return 4 * math.sqrt(max(p * (1 - p), 1e-12) / n)


def test_same_seed_same_draws_other_seed_other_draws():
    """Kills: an unseeded RNG (random.random), a seed that ignores the receiver or the sender."""
    lv = Levels(loss=0.2, p_good_bad=0.05, p_bad_good=0.3, jitter=3, reorder=0.1, duplicate=0.1)
    a, b = _run(lv, 2000), _run(lv, 2000)
    assert a == b, "two links of one (seed, receiver, sender) differ"
    for other in (dict(seed=8), dict(receiver=3), dict(sender=4)):
        assert _run(lv, 2000, **other)[1] != a[1], f"{other}: the same deliveries as seed 7, 1 <- 2"


def test_links_and_kinds_draw_from_their_own_streams():
    """Adding a link, or a level of another fault kind, leaves a link's draws as they were.
    Kills: one RNG per radio (links interleaved), one RNG per link shared by the fault kinds."""
    lv = Levels(loss=0.3)
    alone: Radio[int] = Radio(lv, 5, 0)
    crowd: Radio[int] = Radio(lv, 5, 0)
    lost_alone, lost_crowd = [], []
    for m in range(3000):
        lost_alone.append(alone.offer(1, m, m, m).lost)
        for s in (2, 3, 4):  # other senders in between, each its own link
            crowd.offer(s, m, m, m)
        lost_crowd.append(crowd.offer(1, m, m, m).lost)
    assert lost_alone == lost_crowd, "link 0 <- 1 lost other messages once links 2..4 existed"
    plus = [f.lost for f in _run(Levels(loss=0.3, duplicate=0.5, jitter=4, reorder=0.2), 3000)[0]]
    assert plus == [f.lost for f in _run(lv, 3000)[0]], "adding duplication, jitter and reordering changed which messages were lost"


def test_a_messages_fate_is_keyed_by_its_tick_not_by_what_came_before():
    """A state's fate depends on (seed, link, tick) only: a robot whose cell subscriptions let in
    only some of a sender's states, or which first hears it late, draws what one that heard all
    of them draws. Kills: sequential streams (the draw shifted by any missed message), a burst
    chain stepped per offered message instead of per tick."""
    lv = Levels(loss=0.2, p_good_bad=0.05, p_bad_good=0.3, jitter=3, reorder=0.1, duplicate=0.1)
    every: Link[int] = Link(lv, 3, 1, 2)
    some: Link[int] = Link(lv, 3, 1, 2)
    late: Link[int] = Link(lv, 3, 1, 2)
    kept = set(range(0, 5000, 3)) | set(range(4000, 5000))
    for t in range(5000):
        f = every.offer(t, t, t)
        if t in kept:
            assert some.offer(t, t, t) == f, f"tick {t}: a link offered every third state drew otherwise"
        if t >= 4321:
            assert late.offer(t, t, t) == f, f"tick {t}: a link first offered at tick 4321 drew otherwise"


def test_the_numpy_draws_equal_the_scalar_ones_bit_for_bit():
    """``units`` (world.sim's, all pairs at once) and ``unit`` (a robot's, one link) are one function.
    Kills: a numpy twin that wraps or rounds otherwise (e.g. float keys, a missed shift)."""
    rng = np.random.default_rng(11)
    links = zip(rng.integers(0, 2**40, 60), faults.KINDS * 9, rng.integers(0, 50, 60), rng.integers(0, 50, 60))
    keys = np.array([faults.prefix(s, k, i, j) for s, k, i, j in links], dtype=np.uint64)
    for tick in (0, 1, 7, 1023, 1024, 99_999, 2**40 + 3):
        got = faults.units(keys, tick)
        want = np.array([faults.unit(int(k), tick) for k in keys])
        assert np.array_equal(got, want), f"tick {tick}: numpy and scalar draws differ at {np.flatnonzero(got != want)[:5]}"
        assert ((0 <= got) & (got < 1)).all()
    assert faults.jitter_of(np.array([0.0, 0.999999, 0.5]), 4).tolist() == [faults.jitter_of(u, 4) for u in (0.0, 0.999999, 0.5)] == [0, 4, 2]


def test_a_radio_partition_cuts_exactly_the_links_across_the_group_in_its_window():
    """Kills: a cut of links inside the group, a cut only one way, a window off by one end."""
    f = faults.Faults(partitions=[faults.Partition(robots=[1, 2], start_s=1.0, duration_s=0.5)])
    cuts = faults.cuts_of(f)
    inside: Radio[int] = Radio(Levels(), 0, 1, cuts=cuts)
    outside: Radio[int] = Radio(Levels(), 0, 5, cuts=cuts)
    ns = 1_000_000_000
    for t_ns, sender, radio, want in [
        (ns, 3, inside, True), (ns, 2, inside, False), (ns, 1, outside, True), (ns, 4, outside, False),
        (ns - 1, 3, inside, False), (ns + ns // 2 - 1, 3, inside, True), (ns + ns // 2, 3, inside, False),
    ]:
        fate = radio.offer(sender, 0, 0, 0, t_ns=t_ns)
        assert fate.cut == fate.lost == want, f"{sender} -> {radio.receiver} at {t_ns} ns: cut {fate.cut}, expected {want}"
    with pytest.raises(ValueError, match="partitions.0..robots"):
        f.check("lockstep", 2)


@pytest.mark.parametrize("p", [0.05, 0.3, 0.7])
def test_independent_loss_rate_and_run_length(p):
    """Kills: loss with 1 - p, loss drawn once per link, a lost message delivered anyway."""
    fates, out = _run(Levels(loss=p))
    lost = np.array([f.lost for f in fates])
    tol = _tol(p, N)
    assert abs(lost.mean() - p) < tol, f"loss {p}: measured {lost.mean():.4f} over {N} messages (tolerance {tol:.4f})"
    assert len(out) == N - lost.sum(), "a lost message was delivered, or a kept one was not"
    runs = _runs(lost)
    want = mean_burst(Levels(loss=p))
    assert want == pytest.approx(1 / (1 - p))
    assert abs(runs.mean() - want) < 6 * runs.std() / math.sqrt(runs.size), f"loss {p}: mean run {runs.mean():.3f}, expected {want:.3f}"


def _runs(lost: np.ndarray) -> np.ndarray:
    """Lengths of the runs of consecutive True."""
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


@pytest.mark.parametrize("pgb, pbg, bad, good", [(0.05, 0.25, 1.0, 0.0), (0.1, 0.5, 0.8, 0.02)])
def test_gilbert_elliott_stationary_loss_and_burst_length(pgb, pbg, bad, good):
    """Stationary loss pgb / (pgb + pbg) * loss_bad + pbg / (pgb + pbg) * loss_good from the first
    message on; with loss_bad 1 a burst lasts 1 / p_bad_good messages on average.
    Kills: the chain stepped before the first message from 'good' only (start bias), the
    transition probabilities swapped, loss_good ignored."""
    lv = Levels(p_good_bad=pgb, p_bad_good=pbg, loss_bad=bad, loss_good=good)
    want = pgb / (pgb + pbg) * bad + pbg / (pgb + pbg) * good
    assert stationary_loss(lv) == pytest.approx(want)
    links = 400  # many short links: the start of each is in the stationary distribution too
    first, total = [], []
    for s in range(links):
        fates, _ = _run(lv, 200, sender=s)
        lost = np.array([f.lost for f in fates])
        first.append(lost[0])
        total.append(lost)
    lost = np.concatenate(total)
    # Correlated draws: the standard error of a Markov chain's mean grows by (1 + rho) / (1 - rho).
    rho = 1 - pgb - pbg
    tol = _tol(want, lost.size) * math.sqrt((1 + rho) / (1 - rho))
    assert abs(lost.mean() - want) < tol, f"GE {pgb}/{pbg}/{bad}/{good}: loss {lost.mean():.4f}, stationary {want:.4f} (tolerance {tol:.4f}, n {lost.size})"
    t1 = _tol(want, links)
    assert abs(np.mean(first) - want) < t1, f"first messages lost {np.mean(first):.3f}, stationary {want:.3f} (tolerance {t1:.3f})"
    if bad == 1 and good == 0:
        runs = np.concatenate([_runs(x) for x in total])
        assert mean_burst(lv) == pytest.approx(1 / pbg)
        tb = 4 * runs.std() / math.sqrt(runs.size)
        assert abs(runs.mean() - 1 / pbg) < tb + 0.1, f"mean burst {runs.mean():.3f}, expected {1 / pbg:.3f} (n {runs.size})"


def test_delay_and_jitter_are_uniform_on_their_range():
    """Every delivery comes delay + U{0..jitter} after its offer. Kills: jitter exclusive of its
    upper end, delivery before its due time, jitter applied twice."""
    lv = Levels(delay=3, jitter=4)
    fates, out = _run(lv, step=10)
    late = np.array([at - m * 10 for m, at in out])
    assert late.min() == 3 and late.max() == 7 and set(late) == set(range(3, 8)), f"delays seen {sorted(set(late))}"
    tol = 4 * math.sqrt((5**2 - 1) / 12 / N)
    assert abs(late.mean() - faults.mean_delay(lv)) < tol, f"mean delay {late.mean():.3f}, expected 5 (tolerance {tol:.3f})"
    assert [f.delay for f in fates] == late.tolist(), "the delivery times are not the drawn delays"


def test_reordering_holds_a_message_behind_the_next_one():
    """With probability p a message comes right behind the link's next one: the share of
    deliveries with a lower tick than an earlier one is p. Kills: held messages released at once,
    never released, released ahead of the next one."""
    p = 0.2
    fates, out = _run(Levels(reorder=p, hold=5))
    msgs = np.array([m for m, _ in out])
    assert sorted(msgs.tolist()) == list(range(N)), "a reordered message was lost or duplicated"
    reordered = msgs < np.maximum.accumulate(np.concatenate([[-1], msgs[:-1]]))
    tol = _tol(p, N)
    assert abs(reordered.mean() - p) < tol, f"reorder {p}: measured {reordered.mean():.4f} (tolerance {tol:.4f})"
    held = {m for m, f in enumerate(fates) if f.held}
    # A held message with no kept one within its hold (a run of held ones, or the last) expires in order.
    in_order = {m for m in held if all(k in held for k in range(m + 1, min(m + 5, N - 1) + 1))}
    assert set(msgs[reordered].tolist()) == held - in_order, "the reordered deliveries are not the held messages"
    # Held with nothing after it: released at its due time + hold, not before.
    ln: Link[str] = Link(Levels(reorder=1.0, hold=5), 1, 0, 0)
    ln.offer("x", 100, 100)
    assert ln.due(104) == [] and ln.due(105) == [("x", 105)], "a held message without a successor: released after hold"


def test_duplication_delivers_a_copy_right_behind():
    """Kills: the copy dropped, two copies, a copy delivered elsewhere in the stream."""
    p = 0.15
    fates, out = _run(Levels(duplicate=p))
    msgs = [m for m, _ in out]
    dup = np.array([f.copies == 2 for f in fates])
    tol = _tol(p, N)
    assert abs(dup.mean() - p) < tol, f"duplicate {p}: measured {dup.mean():.4f} (tolerance {tol:.4f})"
    assert len(msgs) == N + dup.sum()
    want = [m for m in range(N) for _ in range(2 if dup[m] else 1)]
    assert msgs == want, "copies not right behind their originals"


def test_a_perfect_link_delivers_everything_at_once_in_order():
    """Kills: an inactive level that still delays, draws, or reorders."""
    assert not Levels().active
    fates, out = _run(Levels(), 1000)
    assert out == [(m, m) for m in range(1000)] and not any(f.lost for f in fates)


# --------------------------------------------------------------------------- the lockstep inbox with a late radio

SCN = load_scenario("paper-free")


def _state(i: int, tick: int) -> protocol.RobotState:
    return protocol.RobotState(run="RUN", tick=tick, t_ns=tick * 10_000_000, id=i, x=float(i), y=0.0, theta=0.0, v=0.0, w=0.0)


def test_lockstep_inbox_late_state_stands_in_once_and_never_goes_back():
    """A state delivered late stands in for its sender's missing tick k-1 state at the next
    command only, never when the k-1 state is there, never older than one already used; the
    radio's having a state satisfies ``heard`` whatever it does with it.
    Kills: late states refused as off-tick (delay = loss), a late state preferred over the k-1
    one, used at two commands, an older one used after a newer."""
    drops = Drops(logging.getLogger("test"))
    inbox = LockstepInbox(drops, Screen(SCN, drops))
    inbox.tick = 10
    assert inbox.on_air(_state(1, 9)) and inbox.on_air(_state(2, 9))
    assert inbox.heard(9, {1, 2}) and inbox.missing(9, {1, 2, 3}) == [3], "the radio has them: nobody waits"
    assert not inbox.on_air(_state(3, 5)), "a state of tick 5 at tick 10 is no lockstep run's"
    assert inbox.deliver(_state(1, 9)) and inbox.deliver(_state(1, 9)), "a duplicate is taken in"
    assert inbox.deliver(_state(2, 7)) and inbox.deliver(_state(1, 6))  # late: 2 has no tick 9 state
    got = {s.id: s.tick for s in inbox.take(10)}
    assert got == {1: 9, 2: 7}, f"take(10): {got}"
    inbox.tick = 11
    assert inbox.take(11) == [], "a late state stood in at two commands"
    inbox.tick = 12
    inbox.deliver(_state(2, 6))  # older than the tick 7 state already used
    assert inbox.take(12) == [], "an older state of robot 2 was used after a newer one"
    assert drops.counters == {"state_off_tick": 1, "state_off_tick.robot3": 1}, f"only the off-tick state is a drop: {drops.counters}"
