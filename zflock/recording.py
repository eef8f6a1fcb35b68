"""The one MCAP log format of every zflock run, written by ``zflock sim`` and ``zflock record`` alike.

- One channel per ``keys.channel(key)`` (the key expression with robot id / cell as ``*``), so a
  channel is one kind of message for all robots; JSON encoding with the msgspec JSON Schema.
- log_time = ``epoch_ns + msg.t_ns`` (simulated time anchored at the run's wall-clock start),
  publish_time = wall clock when recorded; both integer nanoseconds.
- Metadata record ``zflock``: scenario TOML, seed, zflock version, start time, host, run id, mode.
- Small zstd chunks (``CHUNK_BYTES``) so that a SIGKILLed writer loses at most about a second of
  data; ``close`` (also on SIGTERM/SIGINT in the nodes) writes the summary and index.

Reading: ``open_recording`` uses the seeking reader on a finished file and falls back to stream
reading (``log_time_order=False``) on a truncated one, saying so and where it ends.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import msgspec
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

import zflock
from zflock import keys, protocol
from zflock.config import Scenario, to_toml
from zflock.errors import RecordingError

CHUNK_BYTES = 256 * 1024
METADATA_NAME = "zflock"
INVALID_TOPIC_LEAF = "_invalid"  # zflock/<run>/_invalid: payloads that failed validation, kept raw


class InvalidSample(msgspec.Struct, kw_only=True):
    """A sample that failed decoding or validation, kept so that nothing received is lost."""

    key: str
    error: str
    payload: str  # the raw bytes, latin-1 decoded (lossless)
    wall_ns: int


@dataclass
class RunInfo:
    run: str
    scenario_toml: str
    seed: int
    mode: str  # "sim", "lockstep", "realtime"
    epoch_ns: int  # wall clock at simulated t = 0
    robots: int
    version: str = zflock.__version__
    host: str = field(default_factory=socket.gethostname)
    started_ns: int = field(default_factory=time.time_ns)

    def as_metadata(self) -> dict[str, str]:
        return {
            "run": self.run,
            "scenario_toml": self.scenario_toml,
            "seed": str(self.seed),
            "mode": self.mode,
            "epoch_ns": str(self.epoch_ns),
            "robots": str(self.robots),
            "zflock_version": self.version,
            "host": self.host,
            "started_ns": str(self.started_ns),
        }

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> "RunInfo":
        try:
            return cls(
                run=md["run"],
                scenario_toml=md["scenario_toml"],
                seed=int(md["seed"]),
                mode=md["mode"],
                epoch_ns=int(md["epoch_ns"]),
                robots=int(md["robots"]),
                version=md.get("zflock_version", "?"),
                host=md.get("host", "?"),
                started_ns=int(md.get("started_ns", "0")),
            )
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"zflock metadata record is incomplete: {exc}") from exc

    @classmethod
    def for_scenario(cls, scn: Scenario, run: str, mode: str, epoch_ns: int | None = None) -> "RunInfo":
        return cls(
            run=run,
            scenario_toml=to_toml(scn),
            seed=scn.seed,
            mode=mode,
            epoch_ns=time.time_ns() if epoch_ns is None else epoch_ns,
            robots=scn.robots,
        )


_TYPE_BY_TAG = {t.__struct_config__.tag: t for t in protocol.MESSAGE_TYPES}


class Recorder:
    """Writes one run's MCAP file. Not thread-safe: one writer thread."""

    def __init__(self, path: str | Path, info: RunInfo, *, chunk_bytes: int = CHUNK_BYTES) -> None:
        self.path = Path(path)
        self.info = info
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = open(self.path, "wb")
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"zflock {zflock.__version__}")
        self._writer.add_metadata(METADATA_NAME, info.as_metadata())
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self.closed = False

    # -- channels
    def _schema_id(self, name: str, schema: dict) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=msgspec.json.encode(schema))
            self._schemas[name] = sid
        return sid

    def channel_id(self, topic: str, schema_name: str, schema: dict) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema_id(schema_name, schema)
            )
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    # -- messages
    def write_raw(self, topic: str, schema_name: str, schema: dict, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        cid = self.channel_id(topic, schema_name, schema)
        seq = self._seq[cid] = self._seq[cid] + 1
        self._writer.add_message(
            cid, log_time=log_time_ns, data=payload, publish_time=time.time_ns() if publish_time_ns is None else publish_time_ns, sequence=seq
        )
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def write(self, key: str, msg: protocol.Message, payload: bytes | None = None, publish_time_ns: int | None = None) -> None:
        """Record ``msg`` as sent on ``key``; ``payload`` are its wire bytes if at hand (else encoded here)."""
        t = type(msg)
        self.write_raw(
            keys.channel(key),
            t.__name__,
            _schema_for(t),
            protocol.encode(msg) if payload is None else payload,
            self.info.epoch_ns + msg.t_ns,
            publish_time_ns,
        )

    def write_invalid(self, key: str, error: str, payload: bytes, wall_ns: int) -> None:
        rec = InvalidSample(key=key, error=error, payload=bytes(payload).decode("latin-1"), wall_ns=wall_ns)
        topic = f"{keys.run_prefix(self.info.run)}/{INVALID_TOPIC_LEAF}"
        self.write_raw(topic, "InvalidSample", _schema_for(InvalidSample), msgspec.json.encode(rec), wall_ns, wall_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, data)

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        """Finish the file: summary, index, footer. Idempotent."""
        if self.closed:
            return
        self.closed = True
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_SCHEMAS: dict[type, dict] = {}


def _schema_for(t: type) -> dict:
    s = _SCHEMAS.get(t)
    if s is None:
        s = _SCHEMAS[t] = msgspec.json.schema(t)
    return s


# --------------------------------------------------------------------------- reading


@dataclass
class Recording:
    """An opened recording: its run info, and whether (and where) it was cut short."""

    path: Path
    info: RunInfo
    truncated: bool
    note: str  # human-readable: where a truncated file ends
    metadata: dict[str, dict[str, str]]

    def messages(self, topics: list[str] | None = None) -> Iterator[tuple[str, bytes, int, int]]:
        """(topic, payload, log_time_ns, publish_time_ns) in file order (log-time order per writer)."""
        with open(self.path, "rb") as f:
            if not self.truncated:
                reader = make_reader(f)
                it = reader.iter_messages(topics=topics, log_time_order=False)
            else:
                it = NonSeekingReader(f).iter_messages(topics=topics, log_time_order=False)
            try:
                for _schema, channel, message in it:
                    yield channel.topic, message.data, message.log_time, message.publish_time
            except (McapError, EOFError, ValueError, OSError) as exc:
                if not self.truncated:
                    raise RecordingError(f"{self.path}: {exc}") from exc
                # A truncated file ends in a partial record: everything before it was returned.

    def decoded(self, topics: list[str] | None = None) -> Iterator[tuple[str, protocol.Message]]:
        dec = protocol.decoder()
        for topic, payload, _lt, _pt in self.messages(topics):
            if topic.endswith(INVALID_TOPIC_LEAF):
                continue
            yield topic, dec.decode(payload)


def open_recording(path: str | Path) -> Recording:
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"no recording at {path}")
    metadata: dict[str, dict[str, str]] = {}
    truncated = False
    note = ""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            reader.get_summary()
            for md in reader.iter_metadata():
                metadata[md.name] = dict(md.metadata)
        if METADATA_NAME not in metadata:
            raise McapError("no zflock metadata in summary")
    except Exception:  # noqa: BLE001 - any failure of the seeking reader means: read it as a stream
        truncated = True
        metadata, note = _scan_stream(path)
    if METADATA_NAME not in metadata:
        raise RecordingError(f"{path}: not a zflock recording (no '{METADATA_NAME}' metadata record)")
    return Recording(path, RunInfo.from_metadata(metadata[METADATA_NAME]), truncated, note, metadata)


def _scan_stream(path: Path) -> tuple[dict[str, dict[str, str]], str]:
    """Metadata and the end point of a file without summary (a killed writer)."""

    metadata: dict[str, dict[str, str]] = {}
    last_log = None
    count = 0
    size = path.stat().st_size
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Message):
                    count += 1
                    last_log = record.log_time
        except Exception:  # noqa: BLE001 - the partial tail record
            pass
    note = f"truncated: the file ({size} bytes) has no summary; {count} messages readable up to the last complete chunk"
    if last_log is not None:
        note += f", last log_time {last_log} ns"
    return metadata, note
