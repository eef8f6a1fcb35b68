"""A run recorded in several files (``recording.parts``): naming, order, overlap taken once, gaps, folders.

The parts are cut from a real ``zflock sim`` recording with the real ``Recorder`` (as a restarted
recorder writes them: undecoded bytes, the first part's epoch) and analysed by the real CLI.
"""

from __future__ import annotations

import json

import msgspec
import pytest
from helpers import lasting, record_sim, zflock
from PIL import Image

from zflock import protocol, recording
from zflock.config import Limits, load_scenario
from zflock.recording import Recorder, next_part, part_file

_TYPES = {t.__struct_config__.tag: t for t in protocol.MESSAGE_TYPES}
_PER_TICK = ("odom", "cmd", "graph", "status")


@pytest.fixture(scope="module")
def clipped(tmp_path_factory):
    """3 s of paper-free with actuator limits (so clip counts show a message counted twice), recorded whole."""
    scn = msgspec.structs.replace(lasting(load_scenario("paper-free", seed=2), 3.0), limits=Limits(u_max=0.5, tau_max=1.0))
    path = tmp_path_factory.mktemp("whole") / "whole.mcap"
    record_sim(scn, path, run="parts")
    return scn, path


def _cut(whole, folder, spans: list[tuple[int, int]], runs: list[str] | None = None) -> list:
    """Parts 1.. of ``whole`` in ``folder`` (run.mcap, run.part2.mcap ...): part p holds the ticks in spans[p]."""
    src = recording.open_recording(whole)
    msgs = [(t, p, msgspec.json.decode(p)) for t, p, _l, _p in src.messages() if not t.endswith("viz/scene")]
    out = folder / "run.mcap"
    paths = []
    for part, (lo, hi) in enumerate(spans, start=1):
        info = recording.RunInfo.from_metadata(src.info.as_metadata())
        info.part = part
        if runs:
            info.run = runs[part - 1]
        path = part_file(out, part)
        with Recorder(path, info) as rec:
            for topic, payload, m in msgs:
                if lo <= m["tick"] <= hi and (m["type"] in _PER_TICK or m["type"] == "beta"):
                    rec.write_bytes(topic.replace("/parts/", f"/{info.run}/"), _TYPES[m["type"]], payload, m["t_ns"], m.get("id"))
        paths.append(path)
    return paths


def test_overlapping_parts_analyse_as_the_whole_run_each_message_once(clipped, tmp_path):
    """Part 1 ticks 0..200, part 2 ticks 150..300 of a 300-tick run: the folder's goals equal the
    whole file's (clip counts included), the overlap's messages are taken once and counted, no
    gap; --compare of the folder with the file has zero deltas, and its plots are written.
    Mutants killed: overlaps counted twice (clips_u larger), a folder read as its first file
    (ticks 201)."""
    scn, whole = clipped
    folder = tmp_path / "run"
    folder.mkdir()
    _cut(whole, folder, [(0, 200), (150, scn.ticks)])
    full = json.loads(zflock("analyze", str(whole), "--json").stdout)
    res = zflock("analyze", str(folder), "--json")
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(res.stdout)
    keys_ = ("ticks", "robots", "clips_u", "clips_tau", "max_abs_u", "t_heading_s", "d_min", "bound_u", "connected")
    got, want = {k: doc[k] for k in keys_}, {k: full[k] for k in keys_}
    assert got == want and full["clips_u"] > 0, f"folder {got}; whole file {want}"
    rec = doc["recording"]
    overlap = 200 - 150 + 1
    assert rec["gaps"] == [] and rec["duplicates"]["odom"] == overlap * scn.robots and rec["duplicates"]["graph"] == overlap, rec
    cmp = zflock("analyze", "--compare", str(folder), str(whole), "--json", "--plots", str(tmp_path / "cmp"))
    assert cmp.returncode == 0, cmp.stderr[-2000:]
    deltas = json.loads(cmp.stdout)["delta"]
    assert all(v in (0, None) for v in deltas.values()), deltas
    with Image.open(tmp_path / "cmp" / "compare_heading.png") as im:
        assert im.format == "PNG"


def test_a_hole_between_parts_is_a_recording_gap_not_missing_commands(clipped, tmp_path):
    """Parts 0..100 and 131..300: one gap 101..130, commands_missing 0, files named in the text.
    Mutants killed: gaps not reported, the part change counted as 30 missing commands per robot."""
    scn, whole = clipped
    _cut(whole, tmp_path, [(0, 100), (131, scn.ticks)])
    doc = json.loads(zflock("analyze", str(tmp_path / "run.mcap"), str(tmp_path / "run.part2.mcap"), "--json").stdout)
    rec = doc["recording"]
    assert rec["gaps"] == [[101, 130]] and rec["commands_missing"] == 0 and doc["robots"] == scn.robots, rec
    text = zflock("analyze", str(tmp_path)).stdout
    assert "one run in 2 files (run.mcap, run.part2.mcap)" in text and "recording gaps (ticks no file holds): 101..130" in text, text


def test_parts_of_two_runs_are_refused_and_a_new_part_never_overwrites(clipped, tmp_path):
    """A folder holding two runs' files: exit 2 naming both. ``next_part`` of a file of this run is
    the next free part, of another run the file itself (as a fresh recorder). Mutants killed: one
    run's goals computed over another's ticks, a restart writing over run.mcap or over part 2."""
    scn, whole = clipped
    _cut(whole, tmp_path, [(0, 100), (101, scn.ticks)], runs=["one", "two"])
    res = zflock("analyze", str(tmp_path))
    assert res.returncode == 2 and "several runs (one, two)" in res.stderr, res.stderr
    out = tmp_path / "run.mcap"
    assert next_part(out, "one")[:2] == (tmp_path / "run.part3.mcap", 3), "part 2 exists: the next is part 3"
    assert next_part(out, "other")[:2] == (out, 1) and next_part(tmp_path / "absent.mcap", "one")[:2] == (tmp_path / "absent.mcap", 1)
