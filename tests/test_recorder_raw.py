"""The recorder stores what it receives as it travelled, undecoded; the analysis validates on read.

A real ``zflock record`` on a real router; this test is the run's world and robots (one Zenoh
session) and a stranger on the same router, and reads the file back.
"""

from __future__ import annotations

import json
import subprocess

import msgspec
import numpy as np
import zenoh
from helpers import CLI, client_conf, free_port, stop_all, until, zflock

from zflock import keys, protocol, recording
from zflock.config import load_scenario
from zflock.tools.analysis import load

RUN = "raw"
TICKS = 12


def _odom(i: int, k: int, dt: float, **kw) -> protocol.Odometry:
    base = {"x": 4.0 * i, "y": 0.01 * k, "theta": 1.5, "v": 1.0, "w": 0.0}
    return protocol.Odometry(run=RUN, tick=k, t_ns=round(k * dt * 1e9), id=i, **{**base, **kw})


def test_the_recorder_keeps_the_bytes_that_travelled_and_the_analysis_refuses_what_is_implausible(tmp_path):
    """Ticks 0..11 of 15 robots, plus: robot 0's tick-0 odometry as hand-written JSON (spaces, other
    field order), an odometry of robot 3 at (1e6, 0) (outside the arena), a command of robot 4 with
    u = 1e9 (beyond cmd_max), robot 5's odometry on robot 3's key, garbage on robot 2's command
    key, another run's state. The file holds the hand-written bytes exactly; the last three are
    kept raw on _invalid (``invalid_samples`` 3, the recorder's counters name each reason); the analysis refuses the two implausible ones (counted per kind) and
    uses the honest values. Mutants killed: a recorder that re-encodes what it stores, one that
    drops the id check of the key, an analysis without the plausibility checks on read (robot 3
    at x = 1e6, u = 1e9 in force)."""
    scn = load_scenario("paper-free")
    dt, n = scn.timing.dt, scn.robots
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "raw.mcap"
    router = subprocess.Popen([*CLI, "router", "-l", endpoint], stdout=open(tmp_path / "router.log", "wb"), stderr=subprocess.STDOUT)
    rec = None
    try:
        rec = subprocess.Popen([*CLI, "record", "paper-free", "--run", RUN, "--out", str(path), "-e", endpoint],
                               stdout=open(tmp_path / "recorder.log", "wb"), stderr=subprocess.STDOUT)
        s = until(lambda: _open(endpoint), 30, f"a session to {endpoint}")
        token = s.liveliness().declare_subscriber(keys.alive_node(RUN, "recorder"), history=True)
        until(lambda: token.try_recv() is not None or rec.poll() is not None, 60, "the recorder's token")
        pubs: dict[str, zenoh.Publisher] = {}

        def put(key: str, payload: bytes) -> None:
            if key not in pubs:
                pubs[key] = s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            pubs[key].put(payload)

        fields = {"w": 0.0, "v": 1.0, "theta": 1.5, "y": 0.0, "x": 0.0, "id": 0, "t_ns": 0, "tick": 0, "run": RUN, "type": "odom"}
        by_hand = json.dumps(fields, indent=1).encode()
        for k in range(TICKS):
            for i in range(n):
                put(keys.odom(RUN, i), by_hand if (i, k) == (0, 0) else protocol.encode(_odom(i, k, dt)))
                put(keys.cmd(RUN, i), protocol.encode(protocol.Command(run=RUN, tick=k, t_ns=round(k * dt * 1e9), id=i, u=0.1, tau=-0.1, seq=k)))
            put(keys.graph(RUN), protocol.encode(protocol.Graph(run=RUN, tick=k, t_ns=round(k * dt * 1e9))))
            if k == 5:
                put(keys.odom(RUN, 3), protocol.encode(_odom(3, k, dt, x=1e6)))
                put(keys.cmd(RUN, 4), protocol.encode(protocol.Command(run=RUN, tick=k, t_ns=round(k * dt * 1e9), id=4, u=1e9, tau=0.0, seq=k)))
                put(keys.odom(RUN, 3), protocol.encode(_odom(5, k, dt)))
                put(keys.cmd(RUN, 2), b"\xff{garbage")
                other = protocol.RobotState(run="other", tick=k, t_ns=round(k * dt * 1e9), id=1, x=4.0, y=0.0, theta=1.5, v=1.0, w=0.0)
                put(keys.state(RUN, (1, 0), 1), protocol.encode(other))
        t_end = round((TICKS - 1) * dt * 1e9)
        put(keys.status(RUN), protocol.encode(protocol.WorldStatus(run=RUN, tick=TICKS - 1, t_ns=t_end, state="done", ticks=scn.ticks)))
        rc = rec.wait(timeout=60)
        s.close()
    finally:
        stop_all(rec)
        router.terminate()
        router.wait(timeout=30)
    assert rc == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    opened = recording.open_recording(path)
    odom_topic = keys.channel(keys.odom(RUN, 0))
    stored = [p for _t, p, _l, _p in opened.messages([odom_topic])]
    assert stored[0] == by_hand, f"first odometry stored as {stored[0][:80]!r}, sent as {by_hand[:80]!r}"
    invalid = [msgspec.json.decode(p) for _t, p, _l, _p in opened.messages([recording.invalid_topic(RUN)])]
    assert sorted(r["key"] for r in invalid) == sorted([keys.cmd(RUN, 2), keys.odom(RUN, 3), keys.state(RUN, (1, 0), 1)]), invalid
    rp = load(opened)
    assert rp.bad == {"odom: implausible": 1, "cmd: implausible": 1}, rp.bad
    said = {k: v for k, v in rp.health["recorder"].items() if k.startswith("invalid_") and "." not in k}
    assert said == {"invalid_id_mismatch": 1, "invalid_malformed": 1, "invalid_wrong_run": 1}, said
    assert rp.counts[recording.invalid_topic(RUN)] == 3 and rp.ticks.tolist() == list(range(TICKS)), (rp.counts, rp.ticks)
    assert rp.x[5, 3] == 12.0 and rp.u[5, 4] == 0.1 and np.isfinite(rp.x).all(), f"x[5, 3] {rp.x[5, 3]}, u[5, 4] {rp.u[5, 4]}"
    doc = json.loads(zflock("analyze", str(path), "--json", timeout=120).stdout)["recording"]
    assert doc["invalid_samples"] == 3 and doc["undecodable"] == rp.bad, {k: doc[k] for k in ("invalid_samples", "undecodable")}


def _open(endpoint: str):
    try:
        return zenoh.open(client_conf(endpoint))
    except zenoh.ZError:
        return None


def test_the_fast_message_path_writes_what_mcap_s_own_add_message_writes(tmp_path):
    """The same 3,000 messages on 4 channels (log times out of order within a channel, several
    chunks) through ``Recorder``'s fast path and through ``mcap.Writer.add_message``: the indexed
    reader gives the same messages (channel, sequence, both times, bytes) and the same statistics
    and chunk time ranges. Mutants killed: a wrong record length or index offset (the indexed
    reader fails or returns other bytes), statistics not updated, a chunk start time not lowered."""
    from mcap.reader import make_reader

    scn = load_scenario("paper-free")
    info = recording.RunInfo.for_scenario(scn, RUN, "lockstep", epoch_ns=10**18)
    rows = [(keys.channel(keys.odom(RUN, 0)) if j % 4 == 0 else f"zflock/{RUN}/x{j % 4}", f"{{\"m\":{j}}}".encode(), 5_000 * j - (j % 7) * 9_000, j)
            for j in range(3000)]
    got = []
    for fast in (True, False):
        path = tmp_path / f"{fast}.mcap"
        with recording.Recorder(path, info, chunk_bytes=16 * 1024, scene_hz=0) as rec:
            assert (rec._fast is not None) is True, "mcap's internals changed: the fast path is off"
            if not fast:
                rec._fast = None
            for topic, data, log_ns, pub_ns in rows:
                rec.write_raw(topic, "zflock.X", {"type": "object", "properties": {}}, data, log_ns, pub_ns)
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            msgs = [(c.topic, m.sequence, m.log_time, m.publish_time, m.data) for _s, c, m in reader.iter_messages(log_time_order=False)]
            st = summary.statistics
            chunks = sorted((ci.message_start_time, ci.message_end_time) for ci in summary.chunk_indexes)
            got.append((msgs, (st.message_count, st.message_start_time, st.message_end_time, dict(st.channel_message_counts)), chunks))
    assert len(got[0][2]) > 3 and got[0] == got[1], f"fast: {got[0][1]}, {len(got[0][2])} chunks; mcap: {got[1][1]}, {len(got[1][2])} chunks"
