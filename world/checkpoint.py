"""The world's checkpoint: its true state at the tick it last published, so that a world process
killed mid-run is restarted where it was (``zflock world --checkpoint PATH --resume``).

Written after every published tick (msgpack, replaced atomically: a reader sees the old or the
new one, never half), read once at a resumed start. It holds what the next step needs and
nothing a robot could not confirm: tick k, X_k and the commands applied over the step into it
(the obstacle agents' u). The resumed world publishes tick k again; the robots that had already
commanded it send that command again (``agent.node``), so the run goes on as if the world had
never gone: lockstep equals ``zflock sim`` across the restart.
"""

from __future__ import annotations

import os
from pathlib import Path

import msgspec
import numpy as np

from zflock.config import Scenario
from zflock.errors import CheckpointError
from zflock.layouts import State
from zflock.world.physics import Clipped


class Checkpoint(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    run: str
    scenario: str
    robots: int
    tick: int
    t_ns: int
    state: list[list[float]]  # x, y, theta, v, w: 5 rows of N
    applied: list[list[float]]  # u, tau applied over the step into this tick: 2 rows of N
    clipped: list[list[bool]]  # u_clipped, tau_clipped: 2 rows of N


_enc = msgspec.msgpack.Encoder()
_dec = msgspec.msgpack.Decoder(Checkpoint)


def write(path: Path, run: str, scn: Scenario, tick: int, t_ns: int, state: State, applied: Clipped) -> None:
    ck = Checkpoint(
        run=run, scenario=scn.name, robots=scn.robots, tick=tick, t_ns=t_ns,
        state=[a.tolist() for a in state], applied=[applied.u.tolist(), applied.tau.tolist()],
        clipped=[applied.u_clipped.tolist(), applied.tau_clipped.tolist()],
    )
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(_enc.encode(ck))
    os.replace(tmp, path)


def read(path: Path, run: str, scn: Scenario, ticks: int) -> tuple[int, int, State, Clipped]:
    """(tick, t_ns, X_tick, applied) of ``run``'s checkpoint; CheckpointError if it is not this run's."""
    try:
        ck = _dec.decode(path.read_bytes())
    except OSError as exc:
        raise CheckpointError(f"cannot read the checkpoint {path}: {exc}") from exc
    except msgspec.DecodeError as exc:
        raise CheckpointError(f"{path} is no zflock world checkpoint: {exc}") from exc
    n = scn.robots
    if (ck.run, ck.scenario, ck.robots) != (run, scn.name, n):
        raise CheckpointError(f"{path} is run {ck.run!r} ({ck.scenario}, {ck.robots} robots), not {run!r} ({scn.name}, {n} robots)")
    rows = [np.array(r, dtype=float) for r in ck.state]
    if len(rows) != 5 or any(r.shape != (n,) or not np.isfinite(r).all() for r in rows + [np.array(a, float) for a in ck.applied]):
        raise CheckpointError(f"{path}: a state of the wrong shape or not finite")
    if not 0 <= ck.tick < ticks:
        raise CheckpointError(f"{path}: tick {ck.tick} outside the run's 0..{ticks - 1}")
    applied = Clipped(np.array(ck.applied[0], float), np.array(ck.applied[1], float), np.array(ck.clipped[0], bool), np.array(ck.clipped[1], bool))
    return ck.tick, ck.t_ns, State(*rows), applied
