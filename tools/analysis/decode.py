"""How a recording's channels are decoded for analysis (``replay.load``): per-type *view* decoders into numpy columns.

Each channel is decoded by a msgspec decoder of a view of its message type (the fields analysis
needs, with their protocol types, built from ``zflock.protocol``'s Structs), validated on read
(``replay``'s docstring says what is refused), and gathered into columns per kind and part.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from operator import attrgetter
from typing import Literal

import msgspec
import numpy as np

from zflock import keys, protocol
from zflock.config import Scenario
from zflock.nodes.plausibility import TIME_SLACK_NS, Plausible
from zflock.recording.parts import later_copies


def _view(t: type[protocol.Message], names: tuple[str, ...], run: str, **types: object) -> type[msgspec.Struct]:
    """A Struct that decodes only ``names`` of ``t`` (protocol types and defaults; ``types`` overrides), checking tag and run."""
    fields = {f.name: f for f in msgspec.structs.fields(t)}
    spec: list[tuple] = []
    for name in names:
        f = fields[name]
        typ = types.get(name, f.type)
        if f.required:
            spec.append((name, typ))
        elif f.default_factory is not msgspec.NODEFAULT:
            spec.append((name, typ, msgspec.field(default_factory=f.default_factory)))
        else:
            spec.append((name, typ, f.default))
    spec.append(("run", Literal[run]))
    return msgspec.defstruct(f"{t.__name__}View", spec, kw_only=True, tag_field="type", tag=t.__struct_config__.tag)


_BetaAgent = msgspec.defstruct("ProjectionAgentView", [("theta_ddot", float)])


class Topics:
    def __init__(self, run: str) -> None:
        self.odom = keys.channel(keys.odom(run, 0))
        self.cmd = keys.channel(keys.cmd(run, 0))
        self.beta = keys.channel(keys.beta(run, 0))
        self.rx = keys.channel(keys.rx(run, 0))
        self.state = keys.channel(keys.state(run, (0, 0), 0))
        self.graph = keys.graph(run)
        self.status = keys.status(run)
        self.health = keys.channel(keys.health(run, "node"))


def _max_abs_theta_ddot(ms: list) -> np.ndarray:
    return np.fromiter((max((abs(a.theta_ddot) for a in m.agents), default=-math.inf) for m in ms), float, len(ms))


class _Columns:
    """One channel's messages as numpy columns, appended chunk by chunk; list fields flattened with lengths.

    ``parallel``: groups of list fields that must be equally long in each message (default: all of them).
    """

    def __init__(
        self, scalars: dict[str, type], lists: tuple[str, ...] = (), derived: dict | None = None,
        parallel: tuple[tuple[str, ...], ...] | None = None,
    ) -> None:
        self.scalars = scalars
        self.lists = lists
        self.parallel = (lists,) if parallel is None else parallel
        self.derived = derived or {}
        self.parts: dict[str, list[np.ndarray]] = {k: [] for k in (*scalars, *lists, *self.derived)}
        self.len_parts: dict[str, list[np.ndarray]] = {k: [] for k in lists}
        self.file_parts: list[np.ndarray] = []  # per message: the index of the recording part it came from

    def add(self, ms: list, part: int = 0) -> None:
        m = len(ms)
        self.file_parts.append(np.full(m, part, np.int64))
        for name, dtype in self.scalars.items():
            self.parts[name].append(np.fromiter(map(attrgetter(name), ms), dtype, m))
        for name in self.lists:
            values = list(map(attrgetter(name), ms))
            self.len_parts[name].append(np.fromiter(map(len, values), np.int64, m))
            self.parts[name].append(np.fromiter(itertools.chain.from_iterable(values), np.int64))
        for name, fn in self.derived.items():
            self.parts[name].append(fn(ms))

    def finish(
        self, kind: str, n: int, bad: Counter, implausible=None, same: tuple[str, ...] = (), dups: Counter | None = None
    ) -> dict[str, np.ndarray]:
        """Columns without the messages naming a robot >= n, with non-finite numbers, with unequal parallel
        lists, or ``implausible(cols)`` (counted in ``bad``); and without a later part's copy of a message
        whose ``same`` columns an earlier part has (counted in ``dups``). Column "part": each message's part."""
        cols = {k: np.concatenate(v) if v else np.zeros(0, self.scalars.get(k, np.int64)) for k, v in self.parts.items()}
        part = np.concatenate(self.file_parts) if self.file_parts else np.zeros(0, np.int64)
        lens = {k: np.concatenate(v) if v else np.zeros(0, np.int64) for k, v in self.len_parts.items()}
        size = next(iter(cols.values())).size if self.scalars else 0
        keep = np.ones(size, dtype=bool)

        def drop(mask: np.ndarray, reason: str) -> None:
            new = mask & keep
            if new.any():
                bad[f"{kind}: {reason}"] += int(new.sum())
                keep[new] = False

        for name, dtype in self.scalars.items():
            if dtype is float:
                drop(~np.isfinite(cols[name]), "non-finite")
        for name in self.derived:  # a maximum: -inf (nothing to take it over) is fine, NaN and +inf are not
            drop(np.isnan(cols[name]) | (cols[name] == math.inf), "non-finite")
        if "id" in cols:
            drop(cols["id"] >= n, f"robot id outside 0..{n - 1}")
        if self.lists:
            for group in self.parallel:
                for name in group[1:]:
                    drop(lens[name] != lens[group[0]], "list lengths differ")
            for name in ("src", "dst", "senders", "rx_senders"):
                if name in cols and cols[name].size:
                    owner = np.repeat(np.arange(size), lens[name])
                    drop(np.bincount(owner[cols[name] >= n], minlength=size) > 0, f"robot id outside 0..{n - 1}")
        if implausible is not None and size:
            drop(implausible(cols), "implausible")
        if same and dups is not None:
            again = later_copies(part, [cols[k] for k in same]) & keep
            if again.any():
                dups[kind] += int(again.sum())
                keep[again] = False
        out = {k: v[keep] for k, v in cols.items() if k not in self.lists}
        out["part"] = part[keep]
        for name in self.lists:
            out[name] = cols[name][np.repeat(keep, lens[name])]
            out[f"{name}_len"] = lens[name][keep]
        return out


def _plausibility(scn: Scenario) -> dict:
    """Per kind, ``cols -> (M,) bool`` of the messages ``nodes.plausibility.Plausible`` refuses (vectorised, stateless)."""
    p = Plausible(scn)
    ar = p.arena

    def off_time(cols, last: int) -> np.ndarray:
        return (cols["tick"] > last) | (np.abs(cols["t_ns"] - np.round(cols["tick"] * p.dt * 1e9)) > TIME_SLACK_NS)

    def odom(cols) -> np.ndarray:
        theta_max = p.theta0 + ar.w_max * (cols["t_ns"] * 1e-9 + 1.0)
        return (off_time(cols, p.ticks) | ~(np.abs(cols["x"]) <= ar.half_size) | ~(np.abs(cols["y"]) <= ar.half_size)
                | ~(np.abs(cols["v"]) <= ar.v_max) | ~(np.abs(cols["w"]) <= ar.w_max) | ~(np.abs(cols["theta"]) <= theta_max))

    def cmd(cols) -> np.ndarray:
        return off_time(cols, p.ticks - 1) | ~(np.abs(cols["u"]) <= ar.cmd_max) | ~(np.abs(cols["tau"]) <= ar.cmd_max)

    return {"odom": odom, "cmd": cmd}


RX_LISTS = ("rx_senders", "rx_sender_ticks", "rx_age_ns")  # Command's rx log, parallel lists

# Per kind: the columns that make a message the same message in two parts of one run.
_SAME = {"odom": ("tick", "id"), "cmd": ("id", "tick", "seq"), "beta": ("tick", "id"), "graph": ("tick",), "state": ("tick", "id"), "rx": ("tick", "id")}


_EXTRA = {"beta": ("agents",), "graph": ("braked",)}  # fields a kind's view decodes besides its columns


class Decoded:
    """Every channel analysis uses, decoded by per-type view decoders into columns; bad messages counted by reason."""

    def __init__(self, run: str, robots: int, comm: bool, scn: Scenario | None = None) -> None:
        self.n = robots
        self.checks = _plausibility(scn) if scn is not None else {}
        self.dups: Counter[str] = Counter()
        self.bad: Counter[str] = Counter()
        self.first_error: dict[str, str] = {}
        m = protocol
        i, f, b = np.int64, float, bool
        # Over a network: what the laws used, and what each robot took in (its rx log, in its commands)
        nb, rx = (("neighbour_ticks",), RX_LISTS) if comm else ((), ())
        spec = {
            "odom": (m.Odometry, _Columns({"tick": i, "t_ns": i, "id": i, "x": f, "y": f, "theta": f, "v": f, "w": f, "u_clipped": b, "tau_clipped": b})),
            "cmd": (m.Command, _Columns({"tick": i, "t_ns": i, "id": i, "u": f, "tau": f, "seq": i}, (*nb, *rx), parallel=(nb, rx))),
            "beta": (m.ProjectionAgents, _Columns({"tick": i, "id": i}, derived={"theta_ddot": _max_abs_theta_ddot})),
            "graph": (m.Graph, _Columns({"tick": i}, ("src", "dst"))),
            "state": (m.RobotState, _Columns({"tick": i, "id": i})),
            "rx": (m.RxLog, _Columns({"tick": i, "id": i}, ("senders", "sender_ticks", "age_ns"))),
        }
        self.columns = {kind: cols for kind, (_t, cols) in spec.items()}
        self.dec = {
            kind: msgspec.json.Decoder(_view(t, (*c.scalars, *c.lists, *_EXTRA.get(kind, ())), run, agents=list[_BetaAgent]))
            for kind, (t, c) in spec.items()
        }
        self.dec["status"] = msgspec.json.Decoder(_view(m.WorldStatus, ("tick", "state", "ticks", "alive", "reason", "wall_ns"), run))
        self.dec["health"] = msgspec.json.Decoder(_view(m.Health, ("node", "counters"), run))
        self.status: list = []
        self.status_seen: dict[tuple, int] = {}  # (tick, state, wall_ns) -> the part that had it first
        self.health: dict[str, dict[str, int]] = {}
        self.braked: list[tuple[int, int]] = []  # (graph tick, robot) per robot the world braked (Graph.braked)

    def take(self, kind: str, payloads: list[bytes], part: int = 0) -> None:
        decode = self.dec[kind].decode
        ms = []
        append = ms.append
        for p in payloads:
            try:
                append(decode(p))
            except (msgspec.ValidationError, msgspec.DecodeError) as exc:
                reason = f"{kind}: {'invalid' if isinstance(exc, msgspec.ValidationError) else 'malformed'}"
                self.bad[reason] += 1
                self.first_error.setdefault(reason, str(exc))
        if kind == "status":
            for s in ms:
                if self.status_seen.setdefault((s.tick, s.state, s.wall_ns), part) == part:  # once across parts
                    self.status.append(s)
                else:
                    self.dups["status"] += 1
        elif kind == "health":
            for h in ms:
                self.health[h.node] = dict(h.counters)
        elif ms:
            if kind == "graph":
                self.braked += [(m.tick, b) for m in ms for b in m.braked if b < self.n]
            self.columns[kind].add(ms, part)

    def finish(self, kind: str) -> dict[str, np.ndarray]:
        return self.columns[kind].finish(kind, self.n, self.bad, self.checks.get(kind), _SAME[kind], self.dups)


# --------------------------------------------------------------------------- the replay
