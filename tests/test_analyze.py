"""``zflock analyze``: the goals of a recording equal the run's in-memory goals; communication
statistics count exactly the deliveries that were lost; plots, compare and bad input.

Runs are real: ``world.sim.simulate`` with a ``Recorder``, and a lockstep run of real ``Brain``s
recorded channel by channel as the distributed runtime records it (with seeded message loss, a
robot that dies and robots that skip ticks). The CLI is run as a real process.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from helpers import lasting, record_sim, zflock
from PIL import Image

from zflock import keys, protocol, recording
from zflock.agent.brain import Brain
from zflock.config import Limits, Timing, load_scenario
from zflock.layouts import State, initial_state
from zflock.tools import analyze
from zflock.world.goals import GoalTracker, check_precondition
from zflock.world.physics import apply_limits, rk4_step
from zflock.world.sim import simulate


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return zflock("analyze", *args, timeout=timeout)


def short(name: str, seconds: float, **changes):
    scn = load_scenario(name, seed=changes.pop("seed", 1))
    return msgspec.structs.replace(lasting(scn, seconds), **changes)


@pytest.fixture(scope="module")
def free20(tmp_path_factory):
    scn = short("paper-free", 20.0)
    path = tmp_path_factory.mktemp("an") / "free20.mcap"
    return scn, path, record_sim(scn, path)


def test_analyze_json_equals_the_sim_run(free20):
    _scn, path, res = free20
    out = cli(str(path), "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    want = msgspec.to_builtins(res.goals)
    got = {k: doc[k] for k in want}
    assert got == want, f"paper-free 20 s seed 1: analyze {got} != sim {want}"
    assert doc["precondition"] == msgspec.to_builtins(res.precondition) and doc["comm"] is None, doc["precondition"]
    assert doc["recording"]["truncated"] is False and doc["recording"]["undecodable"] == {}, doc["recording"]


@pytest.mark.parametrize(
    "name,seconds,changes",
    [
        ("paper-obstacle", 4.0, {"obstacles": [{"x": 9.6, "y": 0.0, "radius": 1.0}]}),  # agents sensed from tick 0
        ("paper-free", 3.0, {"limits": Limits(u_max=0.5, tau_max=1.0)}),  # clipped commands
        ("random", 2.0, {"seed": 5}),
    ],
)
def test_analyze_equals_the_sim_run_with_obstacles_clipping_random(tmp_path, name, seconds, changes):
    if "obstacles" in changes:
        changes = {"obstacles": [msgspec.convert(o, type=type(load_scenario("paper-obstacle").obstacles[0])) for o in changes["obstacles"]]}
    scn = short(name, seconds, **changes)
    path = tmp_path / "run.mcap"
    res = record_sim(scn, path)
    a = analyze.analyze(path)
    assert a.goals == res.goals, f"{name} {changes}: analyze {a.goals} != sim {res.goals}"
    if "limits" in changes:
        assert res.goals.clips_u > 0 and res.goals.clips_tau > 0, res.goals


# --------------------------------------------------------------------------- lockstep emulation


class Emulated(msgspec.Struct):
    goals: object
    sent: dict[int, int]
    deliveries: int
    staleness: list[int]  # tick - neighbour tick, per neighbour state used
    dropped: set  # (receiver, sender, sender tick)
    expected: set  # deliveries due: receiver within R at the sender's tick and still computing after it


def emulate(scn, path: Path, *, run: str = "lock", loss: float = 0.0, seed: int = 0, dead: tuple[int, int] | None = None, skip_odd: bool = False,
            rx_log: str = "cmd") -> Emulated:
    """A lockstep run of real Brains recorded as the runtime does (odom, state, cmd with its rx lists, graph); GoalTracker fed in memory.

    rx_log: "cmd" (the robots' own), "rx" (older recordings: a separate RxLog message), or
    "resent" (in the command, every command recorded twice, as after a restarted world).

    loss: each state delivery is lost with this probability (seeded). dead = (robot, tick): the
    robot stops from that tick (no odometry, state, rx or command). skip_odd: odd robots compute
    only on even ticks (asynchronous commands: the world holds their last one; states received
    meanwhile are taken in at the next computation).
    """
    rng = np.random.default_rng(seed)
    n, dt, p = scn.robots, scn.timing.dt, scn.params
    st = initial_state(scn)
    brains = [Brain(i, scn) for i in range(n)]
    tracker = GoalTracker(scn, check_precondition(scn, st))
    alive = np.ones(n, dtype=bool)
    u_hold, tau_hold = np.zeros(n), np.zeros(n)
    nbs_hold: list[list[int]] = [[] for _ in range(n)]
    applied = apply_limits(np.zeros(n), np.zeros(n), scn.limits.u_max, scn.limits.tau_max)
    prev: list[protocol.RobotState] = []
    positions: list[np.ndarray] = []
    computed_at: dict[int, set[int]] = {i: set() for i in range(n)}
    sent: dict[int, int] = {i: 0 for i in range(n)}
    dropped: set = set()
    deliveries = 0
    pending: list[list[protocol.RobotState]] = [[] for _ in range(n)]
    staleness: list[int] = []
    with recording.Recorder(path, recording.RunInfo.for_scenario(scn, run, "lockstep")) as rec:
        for k in range(scn.ticks):
            if dead is not None and k == dead[1]:
                alive[dead[0]] = False
            t_ns = round(k * dt * 1e9)
            positions.append(np.stack([st.x, st.y], axis=1))
            states = []
            for i in np.flatnonzero(alive).tolist():
                x, y, th, v, w = (float(a[i]) for a in st)
                od = protocol.Odometry(run=run, tick=k, t_ns=t_ns, id=i, x=x, y=y, theta=th, v=v, w=w, u=float(applied.u[i]), tau=float(applied.tau[i]),
                                       u_clipped=bool(applied.u_clipped[i]), tau_clipped=bool(applied.tau_clipped[i]))
                rec.write(keys.odom(run, i), od)
                s = protocol.RobotState(run=run, tick=k, t_ns=t_ns, id=i, x=x, y=y, theta=th, v=v, w=w, sent_ns=time.time_ns())
                rec.write(keys.state(run, keys.cell_of(x, y, scn.runtime.cell_size), i), s)
                sent[i] += 1
                states.append(s)
                for s_j in prev:  # deliveries queue up at the receiver until it next computes
                    if s_j.id == i:
                        continue
                    if rng.random() < loss:
                        dropped.add((i, s_j.id, s_j.tick))
                    else:
                        pending[i].append(s_j)
                if skip_odd and i % 2 and k % 2:
                    continue
                got, pending[i] = pending[i], []
                deliveries += len(got)
                computed_at[i].add(k)
                rx = {"senders": [g.id for g in got], "sender_ticks": [g.tick for g in got], "age_ns": [int(rng.integers(10_000, 900_000)) for _ in got]}
                if rx_log == "rx":
                    rec.write(keys.rx(run, i), protocol.RxLog(run=run, tick=k, t_ns=t_ns, id=i, **rx))
                d = brains[i].decide(od, list({g.id: g for g in got}.values()), [])  # the latest state per neighbour
                u_hold[i], tau_hold[i], nbs_hold[i] = d.u, d.tau, d.neighbours
                staleness += [k - t for t in d.neighbour_ticks]
                in_cmd = {} if rx_log == "rx" else {f"rx_{k_}": v for k_, v in rx.items()}
                cmd = protocol.Command(run=run, tick=k, t_ns=t_ns, id=i, u=d.u, tau=d.tau, neighbours=d.neighbours,
                                       neighbour_ticks=d.neighbour_ticks, seq=k, **in_cmd)
                for _ in range(2 if rx_log == "resent" else 1):
                    rec.write(keys.cmd(run, i), cmd)
            ids = np.flatnonzero(alive)
            src = [i for i in ids.tolist() for j in nbs_hold[i] if alive[j]]
            dst = [j for i in ids.tolist() for j in nbs_hold[i] if alive[j]]
            rec.write(keys.graph(run), protocol.Graph(run=run, tick=k, t_ns=t_ns, src=src, dst=dst))
            compact = np.full(n, -1)
            compact[ids] = np.arange(ids.size)
            tracker.update(k, t_ns, State(*(a[ids] for a in st)), u_hold[ids], tau_hold[ids], compact[src].astype(np.int64), compact[dst].astype(np.int64),
                           clipped_u=int(applied.u_clipped[ids].sum()), clipped_tau=int(applied.tau_clipped[ids].sum()))
            applied = apply_limits(u_hold, tau_hold, scn.limits.u_max, scn.limits.tau_max)
            st = rk4_step(st, applied.u, applied.tau, dt)
            prev = states
    expected = set()
    for (t, q) in enumerate(positions):
        for i in range(n):
            for j in range(n):
                alive_j = dead is None or j != dead[0] or t < dead[1]
                later = any(c > t for c in computed_at[i])
                if i != j and alive_j and later and np.hypot(*(q[i] - q[j])) < p.R:
                    expected.add((i, j, t))
    return Emulated(tracker.result(), sent, deliveries, staleness, dropped, expected)


@pytest.mark.parametrize(
    "dead,skip_odd,rx_log", [(None, False, "cmd"), ((4, 90), False, "cmd"), (None, True, "cmd"), (None, False, "rx"), ((4, 90), True, "resent")]
)
def test_lockstep_recording_goals_and_exact_loss_counts(tmp_path, dead, skip_odd, rx_log):
    """Kills: rx lists of a resent command counted twice, an older file's RxLog no longer read."""
    scn = load_scenario("paper-free", seed=2, robots=7)
    scn = msgspec.structs.replace(scn, timing=Timing(dt=0.01, duration=1.5))
    path = tmp_path / "lock.mcap"
    em = emulate(scn, path, loss=0.05, seed=11, dead=dead, skip_odd=skip_odd, rx_log=rx_log)
    a = analyze.analyze(path)
    case = f"N=7 loss=0.05 seed=11 dead={dead} skip_odd={skip_odd} rx_log={rx_log}"
    assert a.goals == em.goals, f"{case}: analyze {a.goals} != in-memory {em.goals}"
    c = a.comm
    lost = em.dropped & em.expected
    assert c["lost"] == len(lost) and c["expected"] == len(em.expected) and len(lost) > 0, (
        f"{case}: {c['lost']}/{c['expected']} vs {len(lost)}/{len(em.expected)}"
    )
    assert c["received"] == em.deliveries and c["sent"] == sum(em.sent.values()), f"{case}: {c['received']} {c['sent']}"
    assert {r["id"]: r["sent"] for r in c["per_robot"]} == em.sent, case
    by_pair = {(q["receiver"], q["sender"]): q["lost"] for q in c["pairs"] if q["lost"]}
    want = {}
    for i, j, _t in lost:
        want[(i, j)] = want.get((i, j), 0) + 1
    assert by_pair == want, f"{case}: lost per pair {by_pair} != {want}"
    st = c["staleness_ticks"]
    assert (st["count"], st["max"], st["mean"]) == (len(em.staleness), max(em.staleness), pytest.approx(np.mean(em.staleness))), f"{case}: {st}"
    assert c["age_ms"]["count"] == em.deliveries and 0.01 <= c["age_ms"]["p50"] <= 0.9, f"{case}: {c['age_ms']}"
    if dead is not None:
        assert a.goals.robots == 7 and a.replay.present[-1].sum() == 6, f"the run's 7 robots, 6 alive at the end: {a.goals}"
    text = cli(str(path))
    assert text.returncode == 0 and "communication:" in text.stdout and f"{len(lost)} lost of {len(em.expected)}" in text.stdout, text.stdout


def test_undecodable_messages_are_counted_and_change_nothing(tmp_path):
    scn = short("paper-free", 1.0)
    clean, dirty = tmp_path / "clean.mcap", tmp_path / "dirty.mcap"
    record_sim(scn, clean)
    rec = recording.Recorder(dirty, recording.RunInfo.for_scenario(scn, "sim", "sim"))
    simulate(scn, recorder=rec, run="sim")
    odom, cmd, graph = keys.channel(keys.odom("sim", 0)), keys.channel(keys.cmd("sim", 0)), keys.graph("sim")
    bad = {
        odom: [b"{]", b'{"type":"odom","run":"sim","tick":1,"t_ns":0,"id":15,"x":0,"y":0,"theta":0,"v":0,"w":0}',
               b'{"type":"odom","run":"sim","tick":1,"t_ns":0,"id":0,"x":1e999,"y":0,"theta":0,"v":0,"w":0}',
               b'{"type":"cmd","run":"sim","tick":1,"t_ns":0,"id":0,"u":0,"tau":0}'],
        cmd: [b'{"type":"cmd","run":"elsewhere","tick":1,"t_ns":0,"id":0,"u":99,"tau":0}'],
        graph: [
            b'{"type":"graph","run":"sim","tick":3,"t_ns":0,"src":[0,1],"dst":[2]}',
            b'{"type":"graph","run":"sim","tick":3,"t_ns":0,"src":[40],"dst":[2]}',
        ],
    }
    for topic, payloads in bad.items():
        for payload in payloads:
            rec.write_raw(topic, "x", {}, payload, rec.info.epoch_ns)
    rec.close()
    a, b = analyze.analyze(clean), analyze.analyze(dirty)
    assert b.goals == a.goals, f"bad messages changed the goals: {b.goals} vs {a.goals}"
    assert sum(b.replay.bad.values()) == sum(map(len, bad.values())), b.replay.bad
    out = cli(str(dirty))
    assert out.returncode == 0 and "messages dropped" in out.stdout, out.stdout


def test_plots_write_valid_pngs_and_gif_that_show_the_run(tmp_path, free20, monkeypatch, capsys):
    """``zflock analyze --plots`` (its main, in this process, so matplotlib's figures can be looked
    at as they are saved): every figure draws the run's data, the speed figure exactly the recorded
    speeds. (Counting grey levels of the PNG passed on empty axes: tick labels and the frame have
    more than 10.) Mutants killed: a figure saved before plotting, lines of the wrong series."""
    import matplotlib.figure

    from zflock.tools.analysis import plots
    from zflock.tools.cli import main

    _scn, path, _res = free20
    drawn: dict[str, list[list[np.ndarray]]] = {}  # file -> per axes -> the y data of its lines
    real_savefig = matplotlib.figure.Figure.savefig

    def spy(fig, fname, *a, **kw):
        if isinstance(fname, (str, Path)):  # the GIF's frames go to buffers
            drawn[Path(fname).stem] = [[np.asarray(line.get_ydata(), float) for line in ax.get_lines()] for ax in fig.axes]
        return real_savefig(fig, fname, *a, **kw)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    assert main(["analyze", str(path), "--plots", str(tmp_path / "plots")]) == 0, capsys.readouterr().err
    names = {"orientation", "linear_speed", "angular_speed", "u", "tau", "min_distance", "trajectories", "lyapunov"}
    assert names <= set(drawn), f"figures saved: {sorted(drawn)}"
    for name in names:
        with Image.open(tmp_path / "plots" / f"{name}.png") as im:
            im.verify()
        with Image.open(tmp_path / "plots" / f"{name}.png") as im:
            assert im.format == "PNG" and im.size[0] > 300, f"{name}.png: {im.format} {im.size}"
        data = [y for ax in drawn[name] for y in ax if y.size >= 10 and np.all(np.isfinite(y)) and np.ptp(y) > 0]
        assert data, f"{name}.png: no axes shows a varying series of 10 or more points ({[[y.size for y in ax] for ax in drawn[name]]})"
    rp = analyze.analyze(path).replay
    idx = plots._samples(rp.ticks.size, plots.MAX_POINTS)
    full = drawn["linear_speed"][0]  # the whole-run axes: one line per robot, in id order
    assert len(full) == rp.n and all(np.array_equal(full[i], rp.v[idx, i]) for i in range(rp.n)), "linear_speed.png does not draw v_i(t)"
    with Image.open(tmp_path / "plots" / "flock.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames > 10, gif.n_frames


def test_compare_prints_deltas_and_overlays(tmp_path, free20):
    scn, a_path, res_a = free20
    b_scn = short("paper-free", 20.0, params=msgspec.structs.replace(scn.params, L2=0.5, M2=0.5))
    b_path = tmp_path / "b.mcap"
    res_b = record_sim(b_scn, b_path)
    out = cli("--compare", str(a_path), str(b_path), "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    want = res_b.goals.t_heading_s - res_a.goals.t_heading_s
    assert doc["delta"]["t_heading_s"] == pytest.approx(want) and want != 0, f"M2 1 vs 0.5 (L2 = M2): delta {doc['delta']['t_heading_s']}, want {want}"
    assert doc["a"]["t_heading_s"] == res_a.goals.t_heading_s and doc["b"]["t_heading_s"] == res_b.goals.t_heading_s, doc["delta"]
    text = cli("--compare", str(a_path), str(b_path), "--plots", str(tmp_path / "cmp"))
    assert text.returncode == 0 and "B - A" in text.stdout and "t_heading_s" in text.stdout, text.stdout
    for name in ("compare_heading", "compare_speed", "compare_min_distance", "compare_lyapunov"):
        with Image.open(tmp_path / "cmp" / f"{name}.png") as im:
            assert im.format == "PNG", name


def test_bad_input_exits_2(tmp_path, free20, capsys):
    from zflock.tools.cli import main

    junk = tmp_path / "junk.mcap"
    junk.write_text("hello")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    _scn, good, _res = free20
    scn = short("paper-free", 0.05)
    no_odom = tmp_path / "no_odom.mcap"  # a zflock file whose odometry is all gone
    with recording.Recorder(no_odom, recording.RunInfo.for_scenario(scn, "sim", "sim")) as rec:
        rec.write(keys.status("sim"), protocol.WorldStatus(run="sim", tick=0, t_ns=0, state="running", ticks=5))
    cases = [
        ((str(tmp_path / "absent.mcap"),), "no recording"),
        ((str(junk),), "not an MCAP file"),
        ((str(empty),), "not an MCAP file"),
        ((str(no_odom),), "no readable odometry"),
        ((), "give one RUN.mcap"),
        ((str(good), "--compare", str(good), str(good)), "give one RUN.mcap"),
        (("--compare", str(good)), "expected 2 arguments"),
    ]
    for args, message in cases:
        try:
            rc = main(["analyze", *args])
        except SystemExit as exc:  # argparse's own usage errors
            rc = exc.code
        err = capsys.readouterr().err
        assert rc == 2 and message in err, f"args {args}: rc {rc}, stderr {err!r}"
    out = cli(str(junk))  # and through the installed entry point, as a process
    assert out.returncode == 2 and "not an MCAP file" in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_seq_gaps_counts_skipped_commands_per_robot_not_restarts():
    ids = np.array([0, 1, 0, 1, 0, 0, 1, 0])
    seqs = np.array([0, 0, 1, 1, 4, 5, 3, 0])  # robot 0 skips 2, 3 then restarts at 0; robot 1 skips 2
    got = analyze.seq_gaps(ids, seqs)
    assert got == 3, f"seq_gaps({ids.tolist()}, {seqs.tolist()}) = {got}, expected 2 + 1"
    assert analyze.seq_gaps(np.zeros(0, np.int64), np.zeros(0, np.int64)) == 0


def test_analyze_json_says_what_the_file_holds_and_lacks(tmp_path):
    """``recording.invalid_samples`` counts the samples the recorder kept raw on _invalid and
    ``corrupt_chunks`` the chunks skipped for a bad CRC or compressed data; the text report says
    both. Mutants killed: either key fixed at 0, the invalid topic of another run counted."""
    scn = short("paper-free", 0.3)
    path = tmp_path / "kept.mcap"
    rec = recording.Recorder(path, recording.RunInfo.for_scenario(scn, "sim", "sim"), chunk_bytes=2048)
    simulate(scn, recorder=rec, run="sim")
    for i in range(3):
        rec.write_invalid(keys.odom("sim", i), "malformed: test", b"\xff" * (i + 1), time.time_ns())
    rec.close()
    doc = json.loads(cli(str(path), "--json").stdout)["recording"]
    assert (doc["invalid_samples"], doc["corrupt_chunks"], doc["truncated"]) == (3, 0, False), doc
    text = cli(str(path)).stdout
    assert "kept 3 invalid samples" in text and "corrupt" not in text, text
    data = bytearray(path.read_bytes())
    at = len(data) // 2
    data[at : at + 16] = bytes(16)
    bad = tmp_path / "corrupt.mcap"
    bad.write_bytes(bytes(data))
    doc = json.loads(cli(str(bad), "--json").stdout)["recording"]
    opened = recording.open_recording(bad)
    read = sum(1 for _ in opened.messages())  # chunks are checked as they are read
    assert doc["corrupt_chunks"] == opened.corrupt_chunks >= 1 and read < sum(rec.counts.values()), (doc, opened.corrupt_chunks, read)
    out = cli(str(bad))
    assert out.returncode == 0 and f"WARNING: {doc['corrupt_chunks']} corrupt chunks skipped" in out.stdout, out.stdout


def test_bench_analyze_prints_its_table_in_a_tiny_mode(capsys):
    """python -m zflock.tools.bench.analyze --robots 3 --duration 0.3 --repeat 1: its rows, in order,
    with the analysis equal to the simulation (a value, not a speed)."""
    from zflock.tools.bench import analyze as bench

    assert bench.main(["--robots", "3", "--duration", "0.3", "--repeat", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["measure", "result", "target"] and lines[-1].startswith("(cores:"), lines
    rows = lines[1:-1]
    written = 30 * (3 + 3 + 1) + 2 + 3  # odom + cmd per robot-tick, a graph per tick, two statuses, 10 Hz of scene
    names = [f"analyze 3 robots, 0.3 s, dt 0.01 (30 ticks, {written} msgs)", "analyze goals == in-memory sim goals", "simulate + record",
             "bytes on disk per robot-tick", f"Recorder.write throughput ({2000 * 7} msgs", "recorder chunks: messages per chunk"]
    assert len(rows) == len(names) and all(r.startswith(n) for r, n in zip(rows, names)), rows
    assert rows[1].split()[-2:] == ["True", "True"], rows[1]


@pytest.mark.parametrize("kind", ["plain", "robust"])
def test_analyze_says_which_controller_ran(tmp_path, kind):
    """The controller comes from the recording's scenario: text and --json. Mutants killed: the
    kind hard-coded, read from the default scenario instead of the recording's."""
    from zflock.config import to_toml, with_overrides

    path = tmp_path / "s.toml"
    path.write_text(to_toml(with_overrides(load_scenario("paper-free"), controller=kind, duration=0.5)))
    r = zflock("sim", str(path), "--out", str(tmp_path / "runs"))
    assert r.returncode == 0, r.stderr
    mcap = next((tmp_path / "runs").glob("*/run.mcap"))
    text = zflock("analyze", str(mcap))
    doc = json.loads(zflock("analyze", "--json", str(mcap)).stdout)
    assert f"controller {kind}," in text.stdout.splitlines()[0] and doc["controller"] == kind, (kind, text.stdout[:300], doc.get("controller"))
