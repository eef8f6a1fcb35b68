"""A run recorded in several files: a recorder killed and restarted goes on in a new part.

``zflock record --run RUN --out DIR/run.mcap`` writes ``run.mcap``; started again with the same
``--out`` while that file holds the same run, it writes ``run.part2.mcap`` (then ``part3`` ...),
never touching the earlier parts, with the first part's ``epoch_ns`` so log times go on where
they were. Each part's ``zflock`` metadata says its ``part`` number; a ``zflock.part`` record
says the first tick it holds (written when that tick arrives). ``open_run`` takes several files or
the run's folder and reads them as one ``RunRecording``, parts in order.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zflock.errors import RecordingError
from zflock.recording.reader import ChunkBatch, Recording, open_recording
from zflock.recording.runinfo import RunInfo

PART_RECORD = "zflock.part"  # metadata: part, first_tick, first_t_ns, wall_ns of the part's first odometry
_PART_SUFFIX = re.compile(r"\.part(\d+)$")


def part_file(out: Path, part: int) -> Path:
    """Part ``part`` (1-based) of the recording asked for as ``out``: ``out`` itself, then ``<stem>.part<N>.mcap``."""
    return out if part == 1 else out.with_name(f"{out.stem}.part{part}{out.suffix}")


def next_part(out: Path, run: str) -> tuple[Path, int, RunInfo | None]:
    """Where a recorder of ``run`` asked to write ``out`` writes: (path, part number, part 1's RunInfo or None).

    ``out`` missing, unreadable or of another run: part 1 at ``out`` (as a fresh recorder always
    did). Otherwise the first part number whose file does not exist yet.
    """
    try:
        first = open_recording(out).info
    except RecordingError:
        return out, 1, None
    if first.run != run:
        return out, 1, None
    part = 2
    while part_file(out, part).exists():
        part += 1
    return part_file(out, part), part, first


@dataclass
class RunRecording(Recording):
    """Several recordings of one run read as one: parts in order; ``path`` is the folder or the first file."""

    parts: list[Recording] = field(default_factory=list)

    @property
    def size(self) -> int:
        return sum(p.size for p in self.parts)

    @property
    def summary(self) -> dict | None:
        """The parts' summaries added up (counts, drops, invalid); None if no part was closed."""
        sums = [s for p in self.parts if (s := p.summary) is not None]
        if not sums:
            return None
        out: dict = {"messages": 0, "channels": {}, "drops": {}, "invalid": 0}
        for s in sums:
            out["messages"] += s["messages"]
            out["invalid"] += s["invalid"]
            for name in ("channels", "drops"):
                for k, v in s[name].items():
                    out[name][k] = out[name].get(k, 0) + v
        return out

    def iter_chunks(self, topics: set[str] | None = None) -> Iterator[ChunkBatch]:
        """Every part's chunks in part order; ``end_offset`` counts on across parts, ``part`` is the index."""
        base = 0
        for i, p in enumerate(self.parts):
            for batch in p.iter_chunks(topics):
                yield ChunkBatch(base + batch.end_offset, batch.payloads, i)
            self.corrupt_chunks = sum(q.corrupt_chunks for q in self.parts)
            base += p.size

    def messages(self, topics: list[str] | None = None) -> Iterator[tuple[str, bytes, int, int]]:
        for p in self.parts:
            yield from p.messages(topics)


def _part_no(rec: Recording) -> int:
    return rec.info.part


def run_files(folder: Path) -> list[Path]:
    """The recordings in a run folder: every ``*.mcap`` directly in it."""
    files = sorted(folder.glob("*.mcap"))
    if not files:
        raise RecordingError(f"no recording (*.mcap) in {folder}")
    return files


def open_run(paths: Sequence[str | Path] | str | Path) -> Recording:
    """One recording, a run folder, or several files of one run, opened as one recording.

    A single file is a plain ``Recording``. Several parts: a ``RunRecording`` ordered by part
    number (then start time); RecordingError if they are not all of one run.
    """
    if isinstance(paths, (str, Path)):
        p = Path(paths)
        if not p.is_dir():
            return open_recording(p)
        files, where = run_files(p), p
    else:
        files = [Path(x) for x in paths]
        where = files[0] if files else Path()
    if not files:
        raise RecordingError("no recording given")
    if len(files) == 1:
        return open_recording(files[0])
    recs = sorted((open_recording(f) for f in files), key=lambda r: (_part_no(r), r.info.started_ns))
    runs = sorted({r.info.run for r in recs})
    if len(runs) > 1:
        raise RecordingError(f"{where}: recordings of several runs ({', '.join(runs)}): give the files of one run")
    first = recs[0]
    notes = [f"{r.path.name}: {r.note}" for r in recs if r.truncated]
    return RunRecording(
        path=where, info=first.info, truncated=any(r.truncated for r in recs), note="; ".join(notes),
        metadata=first.metadata, parts=recs,
    )


def later_copies(part: np.ndarray, key_cols: list[np.ndarray]) -> np.ndarray:
    """(M,) True for a message whose key (``key_cols`` per message) a message of an earlier part has too."""
    if part.size == 0 or part.min() == part.max():
        return np.zeros(part.size, dtype=bool)
    order = np.lexsort((part, *reversed(key_cols)))  # by key, then part
    sk = [c[order] for c in key_cols]
    starts = np.ones(order.size, dtype=bool)
    starts[1:] = np.logical_or.reduce([c[1:] != c[:-1] for c in sk])
    first = np.maximum.accumulate(np.where(starts, np.arange(order.size), 0))  # each message's group start
    sp = part[order]
    out = np.zeros(part.size, dtype=bool)
    out[order] = sp != sp[first]
    return out


def recording_gaps(ticks: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) of each run of ticks missing between recorded odometry ticks (ascending, unique).

    The step is the smallest one recorded (1 in lockstep), so a world that sends odometry every
    few ticks has no gaps; a recorder that was down (between two parts) leaves one.
    """
    if ticks.size < 2:
        return []
    d = np.diff(ticks)
    step = int(d.min())
    at = np.flatnonzero(d > step)
    return [(int(ticks[i]) + step, int(ticks[i + 1]) - step) for i in at]
