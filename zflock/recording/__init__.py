"""The one MCAP log format of every zflock run, written by ``zflock sim`` and ``zflock record`` alike.

- One channel per ``keys.channel(key)`` (robot id / cell as ``*``): one kind of message for all
  robots; JSON encoding with the msgspec JSON Schema in the form Foxglove parses.
- log_time = ``epoch_ns + msg.t_ns`` (simulated time anchored at the run's wall-clock start),
  publish_time = wall clock when recorded; both integer nanoseconds.
- Metadata ``zflock`` at the start (``RunInfo``: scenario TOML, seed, version, start time, host,
  run id, mode); ``zflock.summary`` at close (counts per channel, drops, invalid samples).
- ``zflock/<run>/viz/scene``: a ``foxglove.SceneUpdate`` at ``SCENE_HZ`` of simulated time, so
  Foxglove's 3D panel needs no set-up.
- Crash safety: a SIGKILLed writer loses at most the open chunk (about half a second); a
  truncated file is read as far as it goes.

Modules: ``runinfo`` (names, metadata), ``scene`` (Foxglove scene), ``writer`` (``Recorder``),
``reader`` (``open_recording``), ``parts`` (a run recorded in several files: a restarted recorder).
"""

from zflock.recording.parts import PART_RECORD, RunRecording, next_part, open_run, part_file
from zflock.recording.reader import MCAP_MAGIC, ChunkBatch, Recording, open_recording
from zflock.recording.runinfo import (
    INVALID_TOPIC_LEAF,
    METADATA_NAME,
    SCENE_TOPIC_LEAF,
    SUMMARY_NAME,
    InvalidSample,
    RunInfo,
    invalid_topic,
    scene_topic,
)
from zflock.recording.scene import FRAME_ID, SCENE_HZ, SCENE_SCHEMA_NAME, SCENE_STALE_NS, scene_update_schema
from zflock.recording.writer import CHUNK_BYTES, FLUSH_INTERVAL_S, Recorder, schema_for

__all__ = [
    "CHUNK_BYTES",
    "FLUSH_INTERVAL_S",
    "FRAME_ID",
    "INVALID_TOPIC_LEAF",
    "MCAP_MAGIC",
    "PART_RECORD",
    "METADATA_NAME",
    "SCENE_HZ",
    "SCENE_SCHEMA_NAME",
    "SCENE_STALE_NS",
    "SCENE_TOPIC_LEAF",
    "SUMMARY_NAME",
    "ChunkBatch",
    "InvalidSample",
    "Recorder",
    "Recording",
    "RunInfo",
    "RunRecording",
    "invalid_topic",
    "next_part",
    "open_recording",
    "open_run",
    "part_file",
    "scene_topic",
    "scene_update_schema",
    "schema_for",
]
