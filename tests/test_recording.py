"""The MCAP recording: channels, schemas, the Foxglove scene, summary, crash safety, tolerant reading.

Writers are real (``Recorder``, ``world.sim.simulate``; killed writers are real OS processes) and
files are read back with the plain ``mcap`` reader as well as with ``zflock.recording``.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import jsonschema
import msgspec
import numpy as np
import pytest
import zenoh
from helpers import CLI, client_conf, free_port, stop_all, until, zflock
from mcap.reader import make_reader
from mcap.writer import Writer

from zflock import keys, protocol, recording
from zflock.config import Obstacle, Timing, load_scenario
from zflock.errors import RecordingError
from zflock.world.sim import simulate

RUN = "rec"


def near_obstacle_scenario(seconds: float):
    """paper-obstacle with the obstacle beside robot 12 (at (8, 0)) so agents are sensed from tick 0."""
    scn = load_scenario("paper-obstacle", seed=3)
    return msgspec.structs.replace(scn, obstacles=[Obstacle(x=9.6, y=0.0, radius=1.0)], timing=Timing(dt=0.01, duration=seconds))


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    scn = near_obstacle_scenario(1.0)
    path = tmp_path_factory.mktemp("rec") / "sim.mcap"
    with recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "sim")) as rec:
        res = simulate(scn, recorder=rec, run=RUN, keep_trajectory=True)
    return scn, path, res


def _strict(schema):
    """Every object closed (no extra fields) and every listed property required: field names exactly as the schema says."""
    if isinstance(schema, dict):
        out = {k: _strict(v) for k, v in schema.items()}
        if "properties" in schema:
            out["additionalProperties"] = False
            out["required"] = list(schema["properties"])
        return out
    if isinstance(schema, list):
        return [_strict(v) for v in schema]
    return schema


def _foxglove_problems(schema: dict, where: str = "$") -> list[str]:
    """What Foxglove's JSON Schema parser would refuse: it needs objects with "properties", and per
    field either a oneOf of numeric consts or a type boolean/string/number/integer/object/array
    (array items: one of those but array)."""
    if schema.get("type") != "object" or not isinstance(schema.get("properties"), dict):
        return [f"{where}: not an object with properties"]
    problems = []
    for name, f in schema["properties"].items():
        at = f"{where}.{name}"
        if isinstance(f.get("oneOf"), list):
            if not all(isinstance(a.get("const"), (int, float)) for a in f["oneOf"]):
                problems.append(f"{at}: oneOf of non-numbers")
            continue
        t = f.get("type")
        if t == "object":
            problems += _foxglove_problems(f, at)
        elif t == "array":
            item = f.get("items", {})
            if item.get("type") == "object":
                problems += _foxglove_problems(item, at + "[]")
            elif item.get("type") not in ("boolean", "string", "number", "integer"):
                problems.append(f"{at}[]: item type {item.get('type')!r}")
        elif t not in ("boolean", "string", "number", "integer"):
            problems.append(f"{at}: type {t!r}")
    return problems


def test_channels_counts_and_schemas_with_plain_mcap_reader(sim_file):
    scn, path, _res = sim_file
    n, ticks = scn.robots, scn.ticks
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: cid for cid, c in summary.channels.items()}
        counts = {t: summary.statistics.channel_message_counts[cid] for t, cid in topics.items()}
        validators = {}
        for cid, c in summary.channels.items():
            schema = summary.schemas[c.schema_id]
            assert schema.encoding == "jsonschema" and c.message_encoding == "json", f"{c.topic}: {schema.encoding}/{c.message_encoding}"
            validators[cid] = jsonschema.Draft202012Validator(json.loads(schema.data))
            problems = _foxglove_problems(json.loads(schema.data))
            assert not problems, f"{c.topic}: Foxglove cannot parse {schema.name}: {problems}"
        seen: dict[str, int] = {}
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            doc = json.loads(message.data)
            errors = list(validators[channel.id].iter_errors(doc))
            assert not errors, f"{channel.topic}: {errors[0].message} in {doc}"
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    odom, cmd, beta = (keys.channel(f(RUN, 0)) for f in (keys.odom, keys.cmd, keys.beta))
    assert counts[odom] == ticks * n and counts[cmd] == ticks * n, f"ticks={ticks} N={n}: {counts}"
    assert counts[keys.graph(RUN)] == ticks, counts
    assert counts.get(beta, 0) >= ticks, f"robot 12 senses the obstacle every tick: {counts}"
    assert seen == counts, f"messages read {seen} != statistics {counts}"
    scene = recording.scene_topic(RUN)
    assert counts[scene] == math.ceil(ticks * scn.timing.dt * recording.SCENE_HZ), f"10 Hz of {ticks} ticks: {counts[scene]}"


def test_scene_update_is_exactly_the_foxglove_layout_and_shows_the_flock(sim_file):
    scn, path, res = sim_file
    rec = recording.open_recording(path)
    strict = jsonschema.Draft202012Validator(_strict(recording.scene_update_schema()))
    graphs = {m.tick: m for topic, m in rec.decoded([keys.graph(RUN)])}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        (schema,) = [summary.schemas[c.schema_id] for c in summary.channels.values() if c.topic == recording.scene_topic(RUN)]
        assert schema.name == "foxglove.SceneUpdate", schema.name
        updates = [(m.log_time, json.loads(m.data)) for _s, _c, m in reader.iter_messages(topics=[recording.scene_topic(RUN)])]
    assert updates, "no SceneUpdate written"
    for log_time, doc in updates:
        errors = list(strict.iter_errors(doc))
        assert not errors, f"t={log_time}: {errors[0].message}"
        ents = {e["id"]: e for e in doc["entities"]}
        assert set(ents) == {"robots", "edges", "obstacles"}, set(ents)
        stamp = ents["robots"]["timestamp"]
        assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time and ents["robots"]["frame_id"] == "world", stamp
        k = round((log_time - rec.info.epoch_ns) / (scn.timing.dt * 1e9))
        arrows = ents["robots"]["arrows"]
        assert len(arrows) == scn.robots, f"tick {k}: {len(arrows)} arrows"
        for i, a in enumerate(arrows):  # heading theta as a rotation about z by theta
            x, y, th = res.trajectory[k, i, 0], res.trajectory[k, i, 1], res.trajectory[k, i, 2]
            q = a["pose"]["orientation"]
            assert (a["pose"]["position"]["x"], a["pose"]["position"]["y"]) == (x, y), f"tick {k} robot {i}"
            assert math.isclose(math.atan2(2 * q["w"] * q["z"], 1 - 2 * q["z"] ** 2), math.remainder(th, 2 * math.pi), abs_tol=1e-9), f"tick {k} robot {i}"
        g = graphs[k]
        undirected = {(min(s, d), max(s, d)) for s, d in zip(g.src, g.dst, strict=True)}
        (line,) = ents["edges"]["lines"]
        assert line["type"] == 2 and len(line["points"]) == 2 * len(undirected), f"tick {k}: {len(line['points'])} points, {len(undirected)} edges"
        (cyl,) = ents["obstacles"]["cylinders"]
        o = scn.obstacles[0]
        assert (cyl["pose"]["position"]["x"], cyl["pose"]["position"]["y"], cyl["size"]["x"]) == (o.x, o.y, 2 * o.radius), cyl


def test_every_message_schema_parses_in_foxglove_and_validates():
    for t in (*protocol.MESSAGE_TYPES, recording.InvalidSample):
        schema = recording.schema_for(t)
        assert not _foxglove_problems(schema), f"{t.__name__}: {_foxglove_problems(schema)}"
    assert not _foxglove_problems(recording.scene_update_schema())
    health = protocol.Health(run=RUN, tick=1, t_ns=2, node="world", counters={"drops": 3})
    status = protocol.WorldStatus(run=RUN, tick=1, t_ns=2, state="aborted", ticks=9, reason="robot 3 died")
    for msg in (health, status):
        doc = json.loads(protocol.encode(msg))
        jsonschema.validate(doc, recording.schema_for(type(msg)))
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**doc, "type": "other"}, recording.schema_for(type(msg)))


def test_metadata_and_summary_record(tmp_path):
    scn = near_obstacle_scenario(0.05)
    path = tmp_path / "s.mcap"
    info = recording.RunInfo.for_scenario(scn, RUN, "sim", epoch_ns=1_700_000_000_000_000_000)
    rec = recording.Recorder(path, info)
    simulate(scn, recorder=rec, run=RUN)
    rec.write_invalid(keys.odom(RUN, 3), "malformed: truncated", b'{"type":"odom"\xff', 5)
    rec.count_drop("queue_full", 7)
    rec.close()
    rec.close()  # idempotent
    rec.write(keys.graph(RUN), protocol.Graph(run=RUN, tick=99, t_ns=0))  # after close: ignored, counted
    assert rec.drops["after_close"] == 1, rec.drops
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        stats = {summary.channels[cid].topic: c for cid, c in summary.statistics.channel_message_counts.items()}
        invalid = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=[recording.invalid_topic(RUN)])]
    z = md["zflock"]
    assert z["scenario_toml"] == info.scenario_toml and z["seed"] == "3" and z["host"] and z["zflock_version"], z
    assert int(z["started_ns"]) > 0 and z["epoch_ns"] == str(info.epoch_ns), z
    s = md["zflock.summary"]
    assert json.loads(s["channels"]) == stats, f"summary {s['channels']} != mcap statistics {stats}"
    assert json.loads(s["drops"]) == {"queue_full": 7} and s["invalid"] == "1" and int(s["messages"]) == sum(stats.values()), s
    assert invalid[0]["payload"].encode("latin-1") == b'{"type":"odom"\xff' and invalid[0]["key"] == keys.odom(RUN, 3), invalid
    opened = recording.open_recording(path)
    assert not opened.truncated and opened.summary["drops"] == {"queue_full": 7}, (opened.note, opened.summary)


def test_time_based_flush_bounds_what_a_kill_loses(tmp_path):
    """A slow writer (a few messages per second) still hands a chunk to the OS every flush interval."""
    scn = near_obstacle_scenario(1.0)
    path = tmp_path / "slow.mcap"
    rec = recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "realtime"), flush_interval_s=0.05)
    size0 = path.stat().st_size
    deadline = time.monotonic() + 10
    k = 0
    while path.stat().st_size == size0:  # bounded poll: one small message at a time until a chunk lands
        assert time.monotonic() < deadline, "no chunk reached the file within 10 s"
        rec.write(keys.status(RUN), protocol.WorldStatus(run=RUN, tick=k, t_ns=k, state="running", ticks=100))
        k += 1
        time.sleep(0.01)  # the workload's pace (a slow writer), not synchronisation
    partial = recording.open_recording(path)  # the file is still open: readable as a truncated one
    assert partial.truncated and sum(1 for _ in partial.messages()) >= 1, partial.note
    rec.close()


# --------------------------------------------------------------------------- the real `zflock record`, killed

# Simulated time runs at 1 / PACE of wall time: 0.5 s of wall (the flush interval) then holds
# 0.5 / PACE s of data, and the rest of the 0.5 s allowed absorbs the delivery lag router -> recorder.
PACE = 1.1
KILL_TICK = 250  # 2.5 s of simulated time: several chunks closed by time, none by size


class _Feed:
    """A router and the real ``zflock record`` (both OS processes); this test publishes a 15-robot run at ~real time."""

    def __init__(self, tmp_path: Path, run: str) -> None:
        self.run = run
        self.path = tmp_path / f"{run}.mcap"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.router = subprocess.Popen([*CLI, "router", "-l", self.endpoint], stdout=open(tmp_path / "router.log", "wb"), stderr=subprocess.STDOUT)
        self.log = tmp_path / "recorder.log"
        self.recorder = subprocess.Popen([*CLI, "record", "paper-free", "--run", run, "--out", str(self.path), "-e", self.endpoint],
                                         stdout=open(self.log, "wb"), stderr=subprocess.STDOUT)
        self.session = until(self._open, 30, f"a session to the router at {self.endpoint}")
        token = self.session.liveliness().declare_subscriber(keys.alive_node(run, "recorder"), history=True)
        until(lambda: token.try_recv() is not None or self.recorder.poll() is not None, 60, "the recorder's liveliness token")
        assert self.recorder.poll() is None, self.log.read_text()
        self.seen = self.session.declare_subscriber(keys.graph(run), zenoh.handlers.FifoChannel(100000))  # what the router delivered
        self.last_seen = -1
        self.scn = load_scenario("paper-free")

    def _open(self):
        try:
            return zenoh.open(client_conf(self.endpoint))
        except zenoh.ZError:
            return None

    def publish_until(self, tick: int) -> None:
        """Ticks 0..tick, one every PACE x dt of wall time: 15 odometries, 15 commands and a graph each."""
        run, n, dt = self.run, self.scn.robots, self.scn.timing.dt
        pubs = [self.session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in [*(keys.odom(run, i) for i in range(n)), *(keys.cmd(run, i) for i in range(n)), keys.graph(run)]]
        start = time.monotonic()
        for k in range(tick + 1):
            t_ns = round(k * dt * 1e9)
            for i in range(n):
                pubs[i].put(protocol.encode(protocol.Odometry(run=run, tick=k, t_ns=t_ns, id=i, x=4.0 * i, y=0.01 * k, theta=1.5, v=1.0, w=0.0)))
            for i in range(n):
                pubs[n + i].put(protocol.encode(protocol.Command(run=run, tick=k, t_ns=t_ns, id=i, u=0.1, tau=-0.1, seq=k)))
            pubs[-1].put(protocol.encode(protocol.Graph(run=run, tick=k, t_ns=t_ns)))
            delay = start + (k + 1) * dt * PACE - time.monotonic()  # the workload's pace, not synchronisation
            if delay > 0:
                time.sleep(delay)
        self.drain_seen()

    def drain_seen(self) -> int:
        while (x := self.seen.try_recv()) is not None:
            self.last_seen = max(self.last_seen, msgspec.json.decode(x.payload.to_bytes())["tick"])
        return self.last_seen

    def close(self) -> None:
        self.session.close()
        stop_all(self.recorder)
        self.router.terminate()
        self.router.wait(timeout=30)


def _chunk_end_times(path: Path) -> list[int]:
    """message_end_time of every complete chunk, in file order (a truncated tail ends the scan)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    ends = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                if isinstance(record, Chunk) and record.message_end_time:
                    ends.append(record.message_end_time)
        except Exception:  # noqa: BLE001 - the cut-off end of a killed writer's file
            pass
    return ends


def _odom_ticks(rec: recording.Recording, run: str) -> list[int]:
    return sorted(msgspec.json.decode(p)["tick"] for _t, p, _l, _p in rec.messages([keys.channel(keys.odom(run, 0))]))


def test_sigkill_of_zflock_record_loses_at_most_half_a_second_and_analyze_reads_the_rest(tmp_path):
    """The real recorder process, SIGKILLed mid-run, keeps every tick up to at most 0.5 s of
    simulated time before the last one the router had delivered. Mutants killed: FLUSH_INTERVAL_S
    = 1.0 (loses ~0.9 s), flushing by size only (loses everything: 2.5 s of this run fits in one chunk)."""
    feed = _Feed(tmp_path, "kill")
    try:
        feed.publish_until(KILL_TICK)
        os.kill(feed.recorder.pid, signal.SIGKILL)
        feed.recorder.wait(timeout=30)
        delivered = feed.drain_seen()
    finally:
        feed.close()
    rec = recording.open_recording(feed.path)
    assert rec.truncated and "truncated" in rec.note and rec.end_offset <= feed.path.stat().st_size, rec.note
    per_tick = collections.Counter(_odom_ticks(rec, "kill"))
    last = max(per_tick)
    holes = [t for t in range(last) if per_tick[t] != feed.scn.robots]  # the last tick may be cut mid-way
    assert not holes and 0 < per_tick[last] <= feed.scn.robots, f"readable odometry up to tick {last} has incomplete ticks {holes[:10]}"
    lost_s = (delivered - last) * feed.scn.timing.dt
    assert 0 <= lost_s <= 0.5, f"SIGKILL after tick {delivered} (published at 1/{PACE} of real time): readable up to tick {last}, {lost_s:.2f} s lost"
    # Not luck of the moment of the kill: every chunk of the file ends at most 0.5 s of simulated
    # time after the one before (so a kill at any moment loses at most that).
    ends = _chunk_end_times(feed.path)
    gaps = np.diff(ends) * 1e-9
    assert len(ends) >= 4 and gaps.max() <= 0.5, f"{len(ends)} chunks, simulated seconds between their ends {np.round(gaps, 3).tolist()}"
    out = zflock("analyze", str(feed.path), "--json", timeout=120)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["recording"]["truncated"] and doc["recording"]["note"] == rec.note, doc["recording"]
    assert doc["ticks"] == last + 1 and doc["max_abs_u"] == 0.1 and doc["max_abs_tau"] == 0.1, {k: doc[k] for k in ("ticks", "max_abs_u", "max_abs_tau")}
    text = zflock("analyze", str(feed.path), timeout=120)
    assert text.returncode == 0 and "truncated" in text.stdout and "last complete chunk" in text.stdout, text.stdout


def test_sigterm_to_zflock_record_finishes_an_indexed_file_with_everything_delivered(tmp_path):
    """SIGTERM: the recorder drains what it holds, writes summary and index, exits 130 (stopped
    by a signal before the world said done). Mutants killed: no drain after the stop (ticks missing
    at the end), close skipped on a signal (no summary), exit 0 on a signal."""
    feed = _Feed(tmp_path, "term")
    try:
        feed.publish_until(100)
        until(lambda: feed.drain_seen() == 100, 10, "the router delivering the last tick")
        feed.recorder.send_signal(signal.SIGTERM)
        rc = feed.recorder.wait(timeout=30)
        delivered = feed.drain_seen()
    finally:
        feed.close()
    assert rc == 130, f"zflock record after SIGTERM: rc {rc}\n{feed.log.read_text()[-2000:]}"
    with open(feed.path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0, "no summary"
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        n_read = sum(1 for _ in reader.iter_messages())
    assert n_read == summary.statistics.message_count == int(md["zflock.summary"]["messages"]), (n_read, md["zflock.summary"])
    rec = recording.open_recording(feed.path)
    assert not rec.truncated and rec.note == "", rec.note
    ticks = _odom_ticks(rec, "term")
    assert ticks == sorted(t for t in range(delivered + 1) for _ in range(feed.scn.robots)), f"delivered up to {delivered}, recorded up to {max(ticks)}"


def _small_recording(path: Path, chunk_bytes: int = 4096) -> int:
    scn = near_obstacle_scenario(0.3)
    with recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "sim"), chunk_bytes=chunk_bytes) as rec:
        simulate(scn, recorder=rec, run=RUN)
    return sum(rec.counts.values())


def test_every_cut_of_a_file_reads_up_to_its_last_complete_chunk(tmp_path):
    full = tmp_path / "full.mcap"
    total = _small_recording(full)
    data = full.read_bytes()
    assert sum(1 for _ in recording.open_recording(full).messages()) == total
    cut_path = tmp_path / "cut.mcap"
    previous = 0
    rng = np.random.default_rng(7)
    cuts = sorted(set(rng.integers(8, len(data), 150).tolist()) | {8, 9, 100, len(data) - 1})
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        try:
            rec = recording.open_recording(cut_path)
        except RecordingError as exc:
            assert previous == 0 and "not a zflock recording" in str(exc), f"cut {cut}: {exc}"
            continue
        got = sum(1 for _ in rec.messages())
        assert rec.truncated and previous <= got <= total, f"cut {cut} of {len(data)}: {got} messages after {previous} ({rec.note})"
        previous = got
    assert previous > total * 0.8, f"a cut 1 byte short of the end keeps almost everything: {previous} of {total}"


def test_corrupt_chunk_is_skipped_and_counted(tmp_path):
    path = tmp_path / "c.mcap"
    total = _small_recording(path)
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    chunk = chunks[len(chunks) // 3]
    at = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[at : at + 16] = bytes(16)  # zero 16 bytes inside some chunk's compressed data
    path.write_bytes(bytes(data))
    rec = recording.open_recording(path)
    got = sum(1 for _ in rec.messages())
    assert rec.corrupt_chunks >= 1 and 0 < got < total, f"corrupt {rec.corrupt_chunks}, {got} of {total} read"


def test_not_mcap_not_zflock_missing(tmp_path):
    with pytest.raises(RecordingError, match="no recording"):
        recording.open_recording(tmp_path / "absent.mcap")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recording.open_recording(junk)
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata("someone-else", {"k": "v"})
        w.finish()
    with pytest.raises(RecordingError, match="not a zflock recording"):
        recording.open_recording(other)


def test_decoded_skips_and_counts_invalid_messages(tmp_path):
    scn = near_obstacle_scenario(0.02)
    path = tmp_path / "bad.mcap"
    rec = recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "sim"))
    simulate(scn, recorder=rec, run=RUN)
    odom = keys.channel(keys.odom(RUN, 0))
    schema = recording.schema_for(protocol.Odometry)
    bad = [b"{", b'{"type":"odom","run":"other","tick":0,"t_ns":0,"id":0,"x":0,"y":0,"theta":0,"v":0,"w":0}',
           b'{"type":"odom","run":"rec","tick":0,"t_ns":0,"id":99,"x":0,"y":0,"theta":0,"v":0,"w":0}',
           b'{"type":"odom","run":"rec","tick":0,"t_ns":0,"id":0,"x":1e999,"y":0,"theta":0,"v":0,"w":0}']
    for payload in bad:
        rec.write_raw(odom, "zflock.Odometry", schema, payload, rec.info.epoch_ns)
    rec.close()
    opened = recording.open_recording(path)
    good = [m for t, m in opened.decoded([odom])]
    assert opened.undecodable == len(bad) and len(good) == scn.ticks * scn.robots, f"undecodable {opened.undecodable}, good {len(good)}"


def test_threads_write_concurrently_and_close_waits_for_them(tmp_path):
    import threading

    scn = near_obstacle_scenario(1.0)
    path = tmp_path / "threads.mcap"
    rec = recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "realtime"))
    per_thread = 3000

    def writer(i: int) -> None:
        for k in range(per_thread):
            rec.write(keys.odom(RUN, i), protocol.Odometry(run=RUN, tick=k, t_ns=k * 10_000_000, id=i, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))

    # Before the epoch: kept at 0 (first on its channel, so not logged later as a late message).
    rec.write(keys.odom(RUN, 0), protocol.Odometry(run=RUN, tick=0, t_ns=-(2**62), id=0, x=0.0, y=0.0, theta=0.0, v=0.0, w=0.0))
    threads = [threading.Thread(target=writer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    rec.close()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    (cid,) = [c for c, ch in summary.channels.items() if ch.topic.endswith("/odom")]
    assert summary.statistics.channel_message_counts[cid] == 4 * per_thread + 1 and summary.statistics.message_start_time == 0, summary.statistics


def test_close_from_a_signal_handler_interrupting_writes(tmp_path):
    """SIGALRM fires while the main thread is busy writing; its handler closes the recorder."""
    scn = near_obstacle_scenario(1.0)
    path = tmp_path / "alarm.mcap"
    rec = recording.Recorder(path, recording.RunInfo.for_scenario(scn, RUN, "realtime"))
    old = signal.signal(signal.SIGALRM, lambda signum, frame: rec.close())
    try:
        signal.setitimer(signal.ITIMER_REAL, 0.2)
        deadline = time.monotonic() + 30
        k = 0
        while not rec.closed:
            assert time.monotonic() < deadline, "the alarm never closed the recorder"
            rec.write(keys.cmd(RUN, k % 15), protocol.Command(run=RUN, tick=k, t_ns=k, id=k % 15, u=0.0, tau=0.0, neighbours=[1, 2], neighbour_ticks=[0, 0]))
            k += 1
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        n_read = sum(1 for _ in reader.iter_messages())
    assert n_read == summary.statistics.message_count == int(md["zflock.summary"]["messages"]) == k - rec.drops.get("after_close", 0), (n_read, k, rec.drops)
