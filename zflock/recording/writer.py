"""The MCAP writer of every zflock run (``Recorder``) and the JSON Schemas its channels carry.

Crash safety: chunks close at ``CHUNK_BYTES`` or ``FLUSH_INTERVAL_S`` of wall time, whichever
comes first, and go to the OS at once (no Python buffer), so a SIGKILLed writer loses at most the
open chunk: about half a second.

Schemas are named ``zflock.<Message>`` (``foxglove.SceneUpdate`` for the scene). The data section
carries its CRC-32 (``DataEnd``), chunks theirs.

Log time: ``epoch_ns + t_ns``, never earlier than the previous message of its channel. In a
distributed run a message can reach the recorder after a later one of its channel: in realtime a
robot descheduled before its command of tick k is overtaken by another robot's tick k+1 command
on ``robot/*/cmd``, and ``health/*`` reports come whenever a node sends them. Such a message is
logged when it arrived (the channel's latest log time; MCAP's log time is when a message was
recorded), its own tick and ``t_ns`` are in the message, so every channel is in log-time order
in the file and Foxglove plays it without jumps back.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from pathlib import Path
from typing import Self

import msgspec
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

import zflock
from zflock import keys, protocol
from zflock.errors import RecordingError
from zflock.recording.runinfo import METADATA_NAME, SUMMARY_NAME, InvalidSample, RunInfo, invalid_topic, scene_topic
from zflock.recording.scene import SCENE_HZ, SCENE_SCHEMA_NAME, SceneBuilder, scene_update_schema_bytes

CHUNK_BYTES = 256 * 1024  # uncompressed; ~0.4 s of a 15-robot realtime run (~4k msg/s, ~150 B)
FLUSH_INTERVAL_S = 0.5  # wall: a chunk is closed and handed to the OS at least this often
SCHEMA_PREFIX = "zflock."  # schema names: zflock.Odometry, zflock.Command, ...

_SCHEMAS: dict[type, dict] = {}


def _for_viewers(schema: dict) -> dict:
    """msgspec's schema as Foxglove parses JSON Schemas: ``$ref``s inlined, a "type" on every field
    (msgspec leaves it off string enums such as the message tag) and "properties" on every object
    (a free-form map gets an empty one). Still a JSON Schema that validates the same messages."""
    defs = schema.get("$defs", {})

    def walk(node):
        if isinstance(node, list):
            return [walk(v) for v in node]
        if not isinstance(node, dict):
            return node
        ref = node.get("$ref")
        if isinstance(ref, str) and ref.startswith("#/$defs/"):
            return walk(defs[ref.removeprefix("#/$defs/")])
        out = {k: walk(v) for k, v in node.items() if k != "$defs"}
        if "type" not in out and "enum" in out and all(isinstance(v, str) for v in out["enum"]):
            out["type"] = "string"
        if out.get("type") == "object" and "properties" not in out:
            out["properties"] = {}
        return out

    return walk(schema)


def schema_for(t: type) -> dict:
    """The JSON Schema a channel of messages of type ``t`` carries."""
    s = _SCHEMAS.get(t)
    if s is None:
        s = _SCHEMAS[t] = _for_viewers(protocol.json_schema(t) if t in protocol.MESSAGE_TYPES else msgspec.json.schema(t))
    return s


def schema_name(t: type) -> str:
    """The MCAP schema name of a channel of messages of type ``t`` (namespaced, as Foxglove's are)."""
    return SCHEMA_PREFIX + t.__name__


class _OsFile:
    """A write-only file that hands every write straight to the OS, where a SIGKILL cannot take it back.

    The mcap writer writes whole records (a chunk and its indexes at a time), so this costs a few
    system calls per chunk; a Python buffer would instead hold a chunk's tail until the next one.
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fileno(self) -> int:
        return self._fd

    def close(self) -> None:
        os.close(self._fd)


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # MCAP message record: opcode (0x05), length, channel, sequence, log time, publish time


class _FastMessages:
    """``mcap.Writer.add_message`` without its per-message objects and calls: the same record bytes,
    chunk message index and statistics written straight into the writer's open chunk.

    The recorder's CPU per message was mostly the mcap writer's (a ``Message`` object, six
    ``struct.pack`` calls, two seeks per record). This reaches into mcap 1.6's private state, so
    ``attach`` checks it is there and returns None otherwise (then ``add_message`` is used).
    """

    def __init__(self, writer: Writer) -> None:
        self._stats = writer._Writer__statistics  # noqa: SLF001 - see the class docstring
        self._chunks = writer._Writer__chunk_builder  # noqa: SLF001
        self._maybe_finish_chunk = writer._Writer__maybe_finalize_chunk  # noqa: SLF001

    @classmethod
    def attach(cls, writer: Writer) -> _FastMessages | None:
        try:
            fast = cls(writer)
            chunks = fast._chunks
            ok = (chunks is not None and hasattr(chunks.record_writer, "_buffer") and isinstance(chunks.message_indices, dict)
                  and hasattr(fast._stats, "channel_message_counts"))
        except AttributeError:
            return None
        return fast if ok else None

    def add(self, cid: int, seq: int, log_ns: int, pub_ns: int, data: bytes) -> None:
        cb = self._chunks
        buf = cb.record_writer._buffer  # noqa: SLF001 - replaced at every chunk end: looked up each time
        offset = buf.tell()
        if cb.num_messages == 0 or log_ns < cb.message_start_time:
            cb.message_start_time = log_ns
        if log_ns > cb.message_end_time:
            cb.message_end_time = log_ns
        index = cb.message_indices.get(cid)
        if index is None:
            index = cb.message_indices[cid] = MessageIndex(channel_id=cid, records=[])
        index.records.append((log_ns, offset))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEAD.pack(0x05, 22 + len(data), cid, seq, log_ns, pub_ns))
        buf.write(data)
        st = self._stats
        if st.message_count == 0 or log_ns < st.message_start_time:
            st.message_start_time = log_ns
        if log_ns > st.message_end_time:
            st.message_end_time = log_ns
        st.channel_message_counts[cid] += 1
        st.message_count += 1
        self._maybe_finish_chunk()


_scene_encoder = msgspec.json.Encoder()
_KEY_CACHE = 65536
_U64_MAX = 2**64 - 1


def _clamp(ns: int) -> int:
    """MCAP times are unsigned 64-bit; a valid message may still say t_ns < -epoch (it is kept, at time 0)."""
    return min(max(ns, 0), _U64_MAX)


class Recorder:
    """Writes one run's MCAP file.

    Thread-safe (Zenoh callbacks run on their own threads). ``close`` may be called from a signal
    handler: if the handler interrupted a ``write`` on the same thread, the file is finished as
    soon as that write returns, so the handler should then set a stop flag rather than raise.
    Writes after close are counted in ``drops["after_close"]`` and ignored.
    """

    def __init__(
        self,
        path: str | Path,
        info: RunInfo,
        *,
        chunk_bytes: int = CHUNK_BYTES,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        scene_hz: float = SCENE_HZ,
    ) -> None:
        self.path = Path(path)
        self.info = info
        keys.check_run(info.run)
        scn = info.scenario()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file = _OsFile(self.path)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        self._writer = Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD, enable_data_crcs=True)
        self._writer.start(profile="", library=f"zflock {zflock.__version__}")
        self._writer.add_metadata(METADATA_NAME, info.as_metadata())
        self._fast = _FastMessages.attach(self._writer)
        self._flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._last_log: dict[int, int] = {}  # channel -> latest log time written
        self._topic_of_key: dict[str, str] = {}
        self._scene_topic = scene_topic(info.run)
        self._invalid_topic = invalid_topic(info.run)
        self._scene = SceneBuilder(scn, round(1e9 / scene_hz)) if scene_hz > 0 else None
        self._lock = threading.Lock()
        self._local = threading.local()  # .inside: this thread is in write()
        self._close_pending = False
        self.counts: dict[str, int] = {}
        self.late: dict[str, int] = {}  # per channel: messages logged later than their own time
        self.drops: dict[str, int] = {}
        self.closed = False

    # -- channels
    def _schema_id(self, name: str, schema: dict | bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            data = schema if isinstance(schema, bytes) else msgspec.json.encode(schema)
            sid = self._writer.register_schema(name=name, encoding="jsonschema", data=data)
            self._schemas[name] = sid
        return sid

    def _channel_id(self, topic: str, schema_name: str, schema: dict | bytes) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=self._schema_id(schema_name, schema))
            self._channels[topic] = cid
            self._seq[cid] = 0
            self._last_log[cid] = 0
        return cid

    # -- messages (call _add only under the lock)
    def _add(self, topic: str, schema_name: str, schema: dict | bytes, payload: bytes, log_time_ns: int, publish_time_ns: int | None) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel_id(topic, schema_name, schema)
        seq = self._seq[cid] = self._seq[cid] + 1
        if log_time_ns < self._last_log[cid]:  # arrived after a later one: logged when it arrived
            log_time_ns = self._last_log[cid]
            self.late[topic] = self.late.get(topic, 0) + 1
        self._last_log[cid] = log_time_ns
        pub = time.time_ns() if publish_time_ns is None else _clamp(publish_time_ns)
        if self._fast is not None:
            self._fast.add(cid, seq, log_time_ns, pub, payload)
        else:
            self._writer.add_message(cid, log_time=log_time_ns, data=payload, publish_time=pub, sequence=seq)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        now = time.monotonic()
        if now - self._last_flush >= self._flush_interval_s:
            self._writer.flush()  # finishes the open chunk and hands it to the OS
            self._last_flush = now

    def _enter(self) -> bool:
        self._local.inside = True
        self._lock.acquire()
        if self.closed:
            self.drops["after_close"] = self.drops.get("after_close", 0) + 1
            self._exit()
            return False
        return True

    def _exit(self) -> None:
        self._lock.release()
        self._local.inside = False
        if self._close_pending:
            self.close()

    def write_raw(self, topic: str, schema_name: str, schema: dict, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        if not self._enter():
            return
        try:
            self._add(topic, schema_name, schema, payload, _clamp(log_time_ns), publish_time_ns)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        finally:
            self._exit()

    def write(self, key: str, msg: protocol.Message, payload: bytes | None = None, publish_time_ns: int | None = None) -> None:
        """Record ``msg`` as sent on ``key``; ``payload`` are its wire bytes if at hand (else encoded here)."""
        t = type(msg)
        topic = self._topic_of_key.get(key)
        if topic is None:
            if len(self._topic_of_key) >= _KEY_CACHE:  # bounded even if someone floods the key space
                self._topic_of_key.clear()
            topic = self._topic_of_key[key] = keys.channel(key)
        data = protocol.encode(msg) if payload is None else bytes(payload)
        log_ns = _clamp(self.info.epoch_ns + msg.t_ns)
        if not self._enter():
            return
        try:
            self._add(topic, schema_name(t), schema_for(t), data, log_ns, publish_time_ns)
            if self._scene is not None:
                if t is protocol.Odometry:
                    self._scene.odom(msg)
                elif t is protocol.Graph:
                    scene = self._scene.graph(msg, log_ns)
                    if scene is not None:
                        self._add(self._scene_topic, SCENE_SCHEMA_NAME, scene_update_schema_bytes(), _scene_encoder.encode(scene), log_ns, publish_time_ns)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        finally:
            self._exit()

    def write_bytes(self, topic: str, t: type, payload: bytes, t_ns: int, robot: int | None = None, publish_time_ns: int | None = None) -> None:
        """Record a message's wire bytes, undecoded, on ``topic`` (a ``keys.channel``) as a message of type ``t`` at ``t_ns``.

        The recorder's way: it checked only the envelope; ``robot`` is the id the key named (an
        odometry's, for the scene, which decodes what it draws when it draws it).
        """
        log_ns = _clamp(self.info.epoch_ns + t_ns)
        if not self._enter():
            return
        try:
            self._add(topic, SCHEMA_PREFIX + t.__name__, schema_for(t), payload, log_ns, publish_time_ns)
            if self._scene is not None:
                if t is protocol.Odometry:
                    self._scene.odom_raw(robot, payload)
                elif t is protocol.Graph:
                    scene = self._scene.graph_raw(t_ns, payload, log_ns)
                    if scene is not None:
                        self._add(self._scene_topic, SCENE_SCHEMA_NAME, scene_update_schema_bytes(), _scene_encoder.encode(scene), log_ns, publish_time_ns)
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc}") from exc
        finally:
            self._exit()

    def write_invalid(self, key: str, error: str, payload: bytes, wall_ns: int) -> None:
        """Keep a sample that failed ``protocol.decode`` (raw bytes, the reason), on ``zflock/<run>/_invalid``."""
        rec = InvalidSample(key=key, error=error, payload=bytes(payload).decode("latin-1"), wall_ns=wall_ns)
        self.write_raw(self._invalid_topic, schema_name(InvalidSample), schema_for(InvalidSample), msgspec.json.encode(rec), wall_ns, wall_ns)

    def count_drop(self, reason: str, n: int = 1) -> None:
        """Count samples the caller could not record (e.g. a full queue); written to the summary at close."""
        with self._lock:
            self.drops[reason] = self.drops.get(reason, 0) + n

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        if self._enter():
            try:
                self._writer.add_metadata(name, data)
            finally:
                self._exit()

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (a writer idle for long may call this)."""
        if self._enter():
            try:
                self._writer.flush()
                self._last_flush = time.monotonic()
            finally:
                self._exit()

    def summary(self) -> dict[str, str]:
        """The ``zflock.summary`` metadata: counts per channel, drops, invalid samples, late messages per channel (JSON-valued)."""
        return {
            "messages": str(sum(self.counts.values())),
            "channels": msgspec.json.encode(self.counts).decode(),
            "drops": msgspec.json.encode(self.drops).decode(),
            "invalid": str(self.counts.get(self._invalid_topic, 0)),
            "late": msgspec.json.encode(self.late).decode(),
            "closed_ns": str(time.time_ns()),
        }

    def close(self) -> None:
        """Finish the file: summary metadata, chunk, index, footer, fsync. Idempotent."""
        if self.closed:
            return
        if getattr(self._local, "inside", False):
            self._close_pending = True  # a signal handler interrupted write() on this thread
            return
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._close_pending = False
            try:
                self._writer.add_metadata(SUMMARY_NAME, self.summary())
                self._writer.finish()
                os.fsync(self._file.fileno())
            except OSError as exc:
                raise RecordingError(f"cannot finish {self.path}: {exc}") from exc
            finally:
                self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
