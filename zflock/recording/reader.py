"""Reading a zflock recording, finished or cut short.

``open_recording`` uses the indexed summary on a finished file and scans the record stream of a
truncated one (a killed writer), saying so and where it ends. Messages are read by a sequential
walk over the chunks in file order, which is the same for both and much faster than the ``mcap``
reader's per-message objects (``iter_chunks`` hands out payloads per channel).
"""

from __future__ import annotations

import io
import os
import struct
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Metadata
from mcap.stream_reader import get_chunk_data_stream

from zflock import protocol
from zflock.errors import ProtocolError, RecordingError
from zflock.recording.runinfo import INVALID_TOPIC_LEAF, METADATA_NAME, SCENE_TOPIC_LEAF, SUMMARY_NAME, RunInfo

MCAP_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, length
_MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel, sequence, log time, publish time
_RECORD_HEAD_CID = struct.Struct("<BQH")  # opcode, length, and a message's channel id
_OP_MESSAGE, _OP_CHANNEL = int(Opcode.MESSAGE), int(Opcode.CHANNEL)
_MESSAGE_PREFIX = 9 + 22  # record header + message fields before the payload


def _parse(record_type, body: bytes):
    return record_type.read(ReadDataStream(io.BytesIO(body)))


@dataclass
class ChunkBatch:
    """The payloads of one chunk, grouped by topic in file order; ``end_offset``: file position after the chunk."""

    end_offset: int
    payloads: dict[str, list[bytes]]
    part: int = 0  # index of the file in a run recorded in several parts (``parts.RunRecording``)


@dataclass
class _Scan:
    metadata: dict[str, dict[str, str]]
    chunks: int
    end_offset: int  # end of the last complete record
    size: int
    data_end: bool  # the data section ended properly (only the summary may be missing)
    last_log_ns: int | None
    error: str


@dataclass
class Recording:
    """An opened recording: its run info, and whether (and where) it was cut short.

    The readers skip what they cannot read and count it: ``corrupt_chunks`` (bad CRC or
    compression) and, in ``decoded``, ``undecodable`` messages.
    """

    path: Path
    info: RunInfo
    truncated: bool
    note: str  # human-readable: where a truncated file ends
    metadata: dict[str, dict[str, str]]
    end_offset: int | None = None  # truncated: the file position after the last complete record
    corrupt_chunks: int = 0
    undecodable: int = 0

    @property
    def size(self) -> int:
        """Bytes to read (the file's size)."""
        return self.path.stat().st_size

    @property
    def summary(self) -> dict | None:
        """The recorder's ``zflock.summary`` (counts per channel, drops, invalid), None if it never closed."""
        s = self.metadata.get(SUMMARY_NAME)
        if s is None:
            return None
        try:
            return {
                "messages": int(s["messages"]),
                "channels": msgspec.json.decode(s["channels"]),
                "drops": msgspec.json.decode(s["drops"]),
                "invalid": int(s["invalid"]),
            }
        except (KeyError, ValueError, msgspec.DecodeError):
            return None

    def _chunk_buffers(self, channels: dict[int, str]) -> Iterator[tuple[bytes, int]]:
        """(uncompressed records, file offset after the chunk) per readable chunk; top-level channels go into ``channels``."""
        self.corrupt_chunks = 0
        with open(self.path, "rb") as f:
            records, _why = _top_records(f, self.path.stat().st_size)
            for opcode, body, end in records:
                if opcode == Opcode.CHANNEL:
                    c = _parse(Channel, body)
                    channels[c.id] = c.topic
                elif opcode == Opcode.CHUNK:
                    try:
                        stream, n = get_chunk_data_stream(_parse(Chunk, body), validate_crc=True)
                        yield stream.read(n), end
                    except Exception:  # noqa: BLE001 - bad CRC, unknown or broken compression: skip, count
                        self.corrupt_chunks += 1

    def _walk(self, buf: bytes, channels: dict[int, str], ordered: bool):
        """The message records in ``buf``, learning channels on the way.

        ordered: [(channel id, payload, log_time_ns, publish_time_ns)] in record order; else
        {channel id: [payload]} (the fast path: one loop, no per-message calls).
        """
        head = _RECORD_HEAD_CID.unpack_from
        fields = _MESSAGE_FIELDS.unpack_from
        flat: list[tuple[int, bytes, int, int]] = []
        groups: defaultdict[int, list[bytes]] = defaultdict(list)
        o, n = 0, len(buf)
        buf += b"\0\0"  # so that the header-and-channel unpack never runs off the end
        try:
            while o < n:
                op, ln, cid = head(buf, o)  # cid is meaningful only for messages
                if op == _OP_MESSAGE:
                    if o + 9 + ln > n:
                        raise ValueError("message runs past the chunk")
                    if ordered:
                        _cid, _seq, log_t, pub_t = fields(buf, o + 9)
                        flat.append((cid, buf[o + _MESSAGE_PREFIX : o + 9 + ln], log_t, pub_t))
                    else:
                        groups[cid].append(buf[o + _MESSAGE_PREFIX : o + 9 + ln])
                elif op == _OP_CHANNEL:
                    c = _parse(Channel, buf[o + 9 : o + 9 + ln])
                    channels[c.id] = c.topic
                o += 9 + ln
        except (struct.error, McapError, ValueError, UnicodeDecodeError):
            self.corrupt_chunks += 1  # CRC-valid but malformed inside: keep what was walked
        return flat if ordered else groups

    def iter_chunks(self, topics: set[str] | None = None) -> Iterator[ChunkBatch]:
        """Every chunk's payloads of ``topics`` (all if None) grouped by topic, in file order; corrupt chunks skipped."""
        channels: dict[int, str] = {}
        for buf, end in self._chunk_buffers(channels):
            payloads: dict[str, list[bytes]] = {}
            for cid, g in self._walk(buf, channels, ordered=False).items():
                topic = channels.get(cid)
                if topic is not None and (topics is None or topic in topics):
                    payloads.setdefault(topic, []).extend(g)
            yield ChunkBatch(end, payloads)

    def messages(self, topics: list[str] | None = None) -> Iterator[tuple[str, bytes, int, int]]:
        """(topic, payload, log_time_ns, publish_time_ns) in file order (log-time order per writer)."""
        wanted = set(topics) if topics is not None else None
        channels: dict[int, str] = {}
        for buf, _end in self._chunk_buffers(channels):
            for cid, payload, log_t, pub_t in self._walk(buf, channels, ordered=True):
                topic = channels.get(cid)
                if topic is not None and (wanted is None or topic in wanted):
                    yield topic, payload, log_t, pub_t

    def decoded(self, topics: list[str] | None = None) -> Iterator[tuple[str, protocol.Message]]:
        """Every zflock message that passes ``protocol.decode`` for this run; the others are counted in ``undecodable``."""
        dec = protocol.decoder()
        self.undecodable = 0
        for topic, payload, _lt, _pt in self.messages(topics):
            if topic.endswith((INVALID_TOPIC_LEAF, SCENE_TOPIC_LEAF)):
                continue
            try:
                yield topic, protocol.decode(dec, payload, run=self.info.run, robots=self.info.robots)
            except ProtocolError:
                self.undecodable += 1


def _top_records(f, size: int) -> tuple[Iterator[tuple[int, bytes, int]], list[str]]:
    """Walk the top-level records after the magic; the iterator stops at the footer or a cut-off record.

    The second element collects, once the iterator is exhausted, why it stopped early ("" at a clean end).
    """
    why: list[str] = []
    wanted = {Opcode.CHUNK, Opcode.CHANNEL, Opcode.METADATA, Opcode.DATA_END}

    def gen() -> Iterator[tuple[int, bytes, int]]:
        f.seek(len(MCAP_MAGIC))
        pos = len(MCAP_MAGIC)
        while True:
            head = f.read(9)
            if len(head) == 0:
                why.append(f"ends without a footer at byte {pos}")
                return
            if len(head) < 9:
                why.append(f"cut off inside a record header at byte {pos}")
                return
            opcode, length = _RECORD_HEADER.unpack(head)
            end = pos + 9 + length
            if end > size:
                why.append(f"cut off inside a {_opname(opcode)} record at byte {pos}")
                return
            if opcode in wanted:
                body = f.read(length)
                yield opcode, body, end
                if opcode == Opcode.DATA_END:
                    return
            else:
                if opcode == Opcode.FOOTER:
                    return
                f.seek(length, os.SEEK_CUR)
            pos = end

    return gen(), why


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f"unknown (opcode {opcode})"


def open_recording(path: str | Path | Sequence[str | Path]) -> Recording:
    """Open a zflock recording; RecordingError if it is missing, not MCAP, or not zflock's.

    A run folder or several files of one run (a restarted recorder's parts) are opened as one
    ``parts.RunRecording``.
    """
    if not isinstance(path, (str, Path)) or Path(path).is_dir():
        from zflock.recording.parts import open_run  # parts builds on this module

        return open_run(path)
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no recording at {path}")
    try:
        with open(path, "rb") as f:
            magic = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc}") from exc
    if magic != MCAP_MAGIC:
        raise RecordingError(f"{path}: not an MCAP file")
    metadata: dict[str, dict[str, str]] = {}
    truncated = False
    note = ""
    end_offset = None
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            if reader.get_summary() is None:
                raise McapError("no summary section")
            for md in reader.iter_metadata():
                metadata[md.name] = dict(md.metadata)
    except Exception:  # noqa: BLE001 - any failure of the indexed reader means: read it as a stream
        scan = _scan_stream(path)
        metadata = scan.metadata
        truncated = True
        end_offset = scan.end_offset
        note = _truncation_note(scan, metadata)
    if METADATA_NAME not in metadata:
        raise RecordingError(f"{path}: not a zflock recording (no '{METADATA_NAME}' metadata record)")
    return Recording(path, RunInfo.from_metadata(metadata[METADATA_NAME]), truncated, note, metadata, end_offset)


def _scan_stream(path: Path) -> _Scan:
    """Metadata and the end point of a file without a (readable) summary: a killed writer."""
    metadata: dict[str, dict[str, str]] = {}
    chunks = 0
    end_offset = len(MCAP_MAGIC)
    data_end = False
    last_log = None
    size = path.stat().st_size
    with open(path, "rb") as f:
        it, why = _top_records(f, size)
        for opcode, body, end in it:
            end_offset = end
            if opcode == Opcode.METADATA:
                md = _parse(Metadata, body)
                metadata[md.name] = dict(md.metadata)
            elif opcode == Opcode.CHUNK:
                chunks += 1
                (_start, end_t) = struct.unpack_from("<QQ", body, 0)
                last_log = end_t if last_log is None else max(last_log, end_t)
            elif opcode == Opcode.DATA_END:
                data_end = True
    return _Scan(metadata, chunks, end_offset, size, data_end, last_log, why[0] if why else "")


def _truncation_note(scan: _Scan, metadata: dict[str, dict[str, str]]) -> str:
    if scan.data_end:
        return f"summary missing or unreadable (the writer stopped while finishing); all {scan.chunks} chunks are intact"
    note = f"truncated: {scan.error or 'no summary'}; {scan.chunks} complete chunks up to byte {scan.end_offset} of {scan.size}"
    if scan.last_log_ns is not None:
        try:
            epoch = int(metadata[METADATA_NAME]["epoch_ns"])
            note += f", data up to t = {(scan.last_log_ns - epoch) * 1e-9:.3f} s of simulated time"
        except (KeyError, ValueError):
            note += f", last log_time {scan.last_log_ns} ns"
    return note
