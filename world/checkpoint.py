"""The world's checkpoint: its true state at its latest tick (saved just before publishing it), so that a world process
killed mid-run is restarted where it was (``zflock world --checkpoint PATH --resume``).

Written for every tick just before it is published (so no robot is ever ahead of it), read once
at a resumed start. It holds what the next step needs and nothing a robot could not confirm:
tick k, X_k and the commands applied over the step into it (the obstacle agents' u). The resumed
world publishes tick k again; the robots that had already commanded it send that command again
(``agent.ending.LastCommand``) and those that had not seen it take it as new, so the run goes on
as if the world had never gone: lockstep equals ``zflock sim`` across the restart.

Every tick, so it must cost next to nothing (measured: a temp file and a rename cost the world
~0.2-1 ms a tick here): the file has two fixed slots written in turn with one ``pwrite`` each
(header: magic, sequence number, length, CRC-32; then msgpack with the arrays as raw float64
bytes). A write torn by a kill leaves the other slot whole; the reader takes the newest valid one.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import msgspec
import numpy as np

from zflock.config import Scenario
from zflock.errors import CheckpointError
from zflock.layouts import State
from zflock.world.physics import Clipped

MAGIC = b"ZFCK"
_HEAD = struct.Struct("<4sQII")  # magic, sequence, payload length, crc32 of the payload


class Checkpoint(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    run: str
    scenario: str
    robots: int
    tick: int
    t_ns: int
    floats: bytes  # x, y, theta, v, w, u applied, tau applied: 7 rows of N float64
    clipped: bytes  # u_clipped, tau_clipped: 2 rows of N bools


_enc = msgspec.msgpack.Encoder()
_dec = msgspec.msgpack.Decoder(Checkpoint)


class Writer:
    """Robot states of ``scn``'s run into ``path``, two slots in turn."""

    def __init__(self, path: Path, run: str, scn: Scenario) -> None:
        self.run, self.scn = run, scn
        n = scn.robots
        # The longest payload: the arrays plus msgpack's framing and the names (generous).
        self.slot = _HEAD.size + 9 * n * 8 + len(run) + len(scn.name) + 256
        # Numbered on from what the file holds: a resumed world's slots must be the newest.
        self.seq = max((seq for seq, _ in _slots(path.read_bytes())), default=0) if path.exists() else 0
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)

    def write(self, tick: int, t_ns: int, state: State, applied: Clipped) -> None:
        floats = np.concatenate([*state, applied.u, applied.tau]).astype(np.float64, copy=False).tobytes()
        clipped = np.concatenate([applied.u_clipped, applied.tau_clipped]).astype(bool, copy=False).tobytes()
        body = _enc.encode(Checkpoint(self.run, self.scn.name, self.scn.robots, tick, t_ns, floats, clipped))
        self.seq += 1
        os.pwrite(self.fd, _HEAD.pack(MAGIC, self.seq, len(body), zlib.crc32(body)) + body, (self.seq % 2) * self.slot)

    def close(self) -> None:
        os.close(self.fd)


def write(path: Path, run: str, scn: Scenario, tick: int, t_ns: int, state: State, applied: Clipped) -> None:
    """One checkpoint into a fresh file (tests, tools)."""
    w = Writer(path, run, scn)
    try:
        w.write(tick, t_ns, state, applied)
    finally:
        w.close()


def _slots(data: bytes) -> list[tuple[int, bytes]]:
    out, off = [], 0
    while off + _HEAD.size <= len(data):
        magic, seq, length, crc = _HEAD.unpack_from(data, off)
        body = data[off + _HEAD.size: off + _HEAD.size + length]
        if magic == MAGIC and len(body) == length and zlib.crc32(body) == crc:
            out.append((seq, body))
        nxt = data.find(MAGIC, off + 1)
        if nxt < 0:
            break
        off = nxt
    return out


def read(path: Path, run: str, scn: Scenario, ticks: int) -> tuple[int, int, State, Clipped]:
    """(tick, t_ns, X_tick, applied) of ``run``'s newest whole checkpoint; CheckpointError if there is
    none or it is not this run's."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"cannot read the checkpoint {path}: {exc}") from exc
    slots = sorted(_slots(data), reverse=True)
    if not slots:
        raise CheckpointError(f"{path} is no zflock world checkpoint (no whole slot)")
    try:
        ck = _dec.decode(slots[0][1])
    except msgspec.DecodeError as exc:
        raise CheckpointError(f"{path} is no zflock world checkpoint: {exc}") from exc
    n = scn.robots
    if (ck.run, ck.scenario, ck.robots) != (run, scn.name, n):
        raise CheckpointError(f"{path} is run {ck.run!r} ({ck.scenario}, {ck.robots} robots), not {run!r} ({scn.name}, {n} robots)")
    f = np.frombuffer(ck.floats, dtype=np.float64)
    c = np.frombuffer(ck.clipped, dtype=bool)
    if f.size != 7 * n or c.size != 2 * n or not np.isfinite(f).all():
        raise CheckpointError(f"{path}: a state of the wrong shape or not finite")
    if not 0 <= ck.tick < ticks:
        raise CheckpointError(f"{path}: tick {ck.tick} outside the run's 0..{ticks - 1}")
    rows = f.reshape(7, n).copy()
    return ck.tick, ck.t_ns, State(*rows[:5]), Clipped(rows[5], rows[6], c[:n].copy(), c[n:].copy())
