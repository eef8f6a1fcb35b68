"""``zflock record --run RUN --out FILE [SCENARIO]``: record a run's whole key space to MCAP.

Without SCENARIO it asks the run's world for it (``nodes.spec``): the file's metadata holds the
scenario the world runs. Subscribes to ``zflock/<run>/**`` (every kind of data key the run has:
the recording needs them all; one FIFO channel, drained in a loop) and stores each sample's
bytes as they travelled, without decoding them (``Tape.record``): the key says the channel and
the message type; a small envelope decoder per kind reads only the run, tick, ``t_ns`` (log
time) and the id the key must match. What fails there (a stranger's key, another run, a payload
too long for its kind, a wrong type, an id unlike the key's) goes raw to ``_invalid``, counted per
reason and sender; the rest is validated by the analysis on read (``tools.analysis.replay``,
which counts what it refuses). Only ``world/status`` is decoded in full (``protocol.Intake``,
``nodes.plausibility``): it says when the run ends. A "done" or "aborted" followed by more
odometry was not the world's: the recording goes on.

A restarted recorder (same ``--run``, same ``--out``) writes the next part of the run beside the
first (``recording.parts``: ``run.part2.mcap``), never over it. Declares the ``alive/recorder``
token once subscribed, so that a world waiting for it knows recording has begun. Finishes the
file and exits 0 once the world says done or aborted and the key space has been quiet for
``QUIET_S`` with the world's token gone (or ``DRAIN_MAX_S`` after); exits 130 on SIGTERM/SIGINT
before that; exits ``WORLD_LOST_EXIT`` once the world's token has been gone (or never come) for
``runtime.run_timeout`` wall seconds. A world that returns within it is recorded on in the same file.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Literal, NamedTuple

import msgspec
import zenoh

from zflock import keys, protocol
from zflock.config import load_scenario
from zflock.errors import ProtocolError
from zflock.nodes import runner, spec
from zflock.nodes.plausibility import Plausible, claimed_robot
from zflock.nodes.runner import Node, Stopped, Waker, run_id
from zflock.recording import Recorder, RunInfo
from zflock.recording.parts import PART_RECORD, next_part
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session

QUIET_S = 0.5  # after done: stop once nothing arrived for this long ...
DRAIN_MAX_S = 10.0  # ... or this long after done at most
CHANNEL = 1 << 20  # samples the channel holds while the writer catches up (back-pressure beyond)
POLL_S = 0.05  # while the world is gone or done: how often the loop looks at the clock
WORLD_LOST_EXIT = 3  # exit status: the world was gone for run_timeout, the file is finished
WAKE_LEAF = "recorder-wake"  # session-local key: the world's token changed, look at the clock
_ROUTES = 65536  # keys remembered (bounded even if someone floods the key space)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="built-in name or TOML path for the metadata (default: ask the run's world)")
    p.add_argument("--run", required=True, type=run_id, help="run id")
    p.add_argument("--out", required=True, type=Path, help="MCAP file to write (exists with this run: the next part beside it)")
    spec.add_start_timeout(p)
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


def main(conf: zenoh.Config, args: argparse.Namespace, node: Node) -> int:
    with open_session(conf) as session:
        if args.scenario is None:
            scn, _ = spec.fetch(session, args.run, robot=None, timeout_s=args.start_timeout, stop=node.stop, drops=node.drops)
        else:
            scn = load_scenario(args.scenario)
        path, part, first = next_part(args.out, args.run)
        info = RunInfo.for_scenario(scn, args.run, scn.runtime.mode, epoch_ns=None if first is None else first.epoch_ns)
        info.part = part
        with Recorder(path, info) as rec:
            tape = Tape(rec, protocol.Intake(args.run, scn.robots, len(scn.obstacles)), node, Plausible(scn))
            sub = session.declare_subscriber(keys.everything(args.run), zenoh.handlers.FifoChannel(CHANNEL))
            waker = Waker(session, f"{keys.run_prefix(args.run)}/{WAKE_LEAF}")
            tape.waker = waker
            world = session.liveliness().declare_subscriber(keys.alive_node(args.run, "world"), node.drops.guard(tape.on_world, "world_alive"), history=True)
            token = session.liveliness().declare_token(keys.alive_node(args.run, "recorder"))
            node.log.info("recording run %s to %s (part %d)", args.run, path, part)
            try:
                tape.follow(sub, scn.runtime.run_timeout)
            except Stopped:
                pass
            while (sample := sub.try_recv()) is not None:  # what is already here goes in too
                tape.record(sample)
            waker.close()
            token.undeclare()
            world.undeclare()
            tape.close()
            node.log.info("recorded %d messages (%d invalid) to %s", tape.counters["recorded"], tape.counters["invalid"], path)
    if tape.lost:
        return WORLD_LOST_EXIT
    return 130 if node.stop.requested and tape.done_at is None else 0


class _Route(NamedTuple):
    """What a concrete key says, worked out once per key: where its samples go and how to check them."""

    kind: str
    topic: str
    type: type
    robot: int | None  # the id the key names (robot keys)
    node: str | None  # health/<node>
    limit: int
    head: msgspec.json.Decoder


def _head_decoder(run: str, kind: str) -> msgspec.json.Decoder:
    """Decodes only the envelope of a ``kind`` message (its tag, run, tick, t_ns, and id or node); skips the rest."""
    t = protocol.KIND_TYPES[kind]
    fields: list[tuple] = [("run", Literal[run]), ("tick", int), ("t_ns", int)]
    names = set(t.__struct_fields__)
    if "id" in names:
        fields.append(("id", int))
    if "node" in names:
        fields.append(("node", str))
    head = msgspec.defstruct(f"{t.__name__}Head", fields, kw_only=True, tag_field="type", tag=t.__struct_config__.tag)
    return msgspec.json.Decoder(head)


class Tape:
    """Every sample of the run into the recording: valid envelopes as they travelled, the rest raw on _invalid."""

    def __init__(self, rec: Recorder, intake: protocol.Intake, node: Node, plausible: Plausible) -> None:
        self.rec = rec
        self.intake = intake
        self.plausible = plausible
        self.node = node
        self.counters = {"recorded": 0, "invalid": 0}
        self.last: protocol.WorldStatus | None = None
        self.done_at: float | None = None
        self.lost = False  # ended because the world was gone for run_timeout
        self.world_present = False  # the world's liveliness token (set from a Zenoh callback)
        self.world_changed = time.monotonic()  # when it last came or went (or the recorder started)
        self.waker: Waker | None = None
        self.first_tick: int | None = None  # this part's first odometry tick
        self._routes: dict[str, _Route] = {}
        self._heads = {kind: _head_decoder(intake.run, kind) for kind in protocol.KIND_TYPES}

    def on_world(self, sample: zenoh.Sample) -> None:
        self.world_present = sample.kind == zenoh.SampleKind.PUT
        self.world_changed = time.monotonic()
        if self.waker is not None:
            self.waker.wake()  # the main loop may be blocked in recv: let it look at the clock

    def _route(self, key: str) -> _Route:
        info = keys.parse(key)  # ValueError: not a data key
        if info.run != self.intake.run:
            raise ProtocolError(f"key {key[:200]!r} is not of run {self.intake.run!r}", "wrong_run")
        if len(self._routes) >= _ROUTES:
            self._routes.clear()
        r = self._routes[key] = _Route(
            info.kind, keys.channel(key), protocol.KIND_TYPES[info.kind], info.robot, info.node, self.intake.limits[info.kind], self._heads[info.kind]
        )
        return r

    def _check(self, key: str, payload: bytes) -> tuple[_Route, object]:
        """The key's route and the payload's envelope; ProtocolError with the reason the sample is refused."""
        r = self._routes.get(key)
        if r is None:
            try:
                r = self._route(key)
            except ValueError as exc:
                raise ProtocolError(str(exc)[:200], "bad_key") from None
        if len(payload) > r.limit:
            raise ProtocolError(f"{key}: {len(payload)} B, a {r.kind} message is at most {r.limit} B", "too_large")
        try:
            head = r.head.decode(payload)
        except msgspec.ValidationError as exc:
            where = str(exc)  # the reasons the full decode gives for another run's or type's message
            reason = "wrong_run" if where.endswith("`$.run`") else "wrong_type" if where.endswith("`$.type`") else "invalid"
            raise ProtocolError(f"{key}: {reason}: {exc}", reason) from None
        except msgspec.DecodeError as exc:
            raise ProtocolError(f"{key}: malformed: {exc}", "malformed") from None
        if (r.robot is not None and head.id != r.robot) or (r.node is not None and head.node != r.node):
            raise ProtocolError(f"{key} carries robot id {getattr(head, 'id', '?')} / node {getattr(head, 'node', '?')!r}", "id_mismatch")
        return r, head

    def record(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if self.waker is not None and key == self.waker.key:
            return  # our own wake-up, not the run's
        try:
            r, head = self._check(key, payload)
            if r.kind == "status":
                msg = self.intake.take(key, payload)  # the one kind decoded in full: it says when the run ends
                self.plausible.check(msg)
        except ProtocolError as exc:
            self.rec.write_invalid(key, str(exc), payload, time.time_ns())
            self.counters["invalid"] += 1
            self.node.drops.count(f"invalid_{exc.reason}", f"{key[:200]}: {exc}", sender=claimed_robot(key, self.plausible.robots))
            return
        self.rec.write_bytes(r.topic, r.type, payload, head.t_ns, r.robot)
        self.counters["recorded"] += 1
        if r.kind == "odom":
            if self.first_tick is None:
                self.first_tick = head.tick
                self.rec.add_metadata(PART_RECORD, {
                    "part": str(self.rec.info.part), "first_tick": str(head.tick), "first_t_ns": str(head.t_ns), "wall_ns": str(time.time_ns()),
                })
            if self.done_at is not None:  # the world still runs: that end was a lie
                self.node.drops.count("status_contradicted", f"odometry of tick {head.tick} after {self.last.state if self.last else '?'}")
                self.done_at = None
        elif r.kind == "status":
            self.last = msg
            if msg.state in ("done", "aborted") and self.done_at is None:
                self.done_at = time.monotonic()
                self.node.log.info("world %s at tick %d; draining", msg.state, msg.tick)

    def follow(self, sub: zenoh.Subscriber, run_timeout_s: float) -> None:
        """Record until a stop; the world's end and the key space quiet for QUIET_S; or the world gone for run_timeout_s."""
        stop = self.node.stop
        quiet_since = time.monotonic()
        while not stop.requested:
            sample = sub.try_recv()
            if sample is None:
                now = time.monotonic()
                if self.done_at is not None:
                    if (now - quiet_since >= QUIET_S and not self.world_present) or now - self.done_at >= DRAIN_MAX_S:
                        return
                elif self.world_present:
                    sample = stop.recv(sub)  # a wake-up sample comes when the world's token goes
                elif now - self.world_changed >= run_timeout_s:
                    self.node.log.error("the world has been gone for %.0f s (run_timeout): finishing the recording", now - self.world_changed)
                    self.lost = True
                    return
                if sample is None:
                    time.sleep(POLL_S)  # draining after done, or waiting out a lost world: bounded poll
                    continue
            quiet_since = time.monotonic()
            self.record(sample)

    def close(self) -> None:
        """The recorder's own counters, last, at the time of the world's last status."""
        run = self.intake.run
        tick, t_ns = (self.last.tick, self.last.t_ns) if self.last else (0, 0)
        counters = {**self.counters, **self.node.drops.counters}  # what it refused too, per reason and sender
        health = protocol.Health(run=run, tick=tick, t_ns=t_ns, node="recorder", counters=counters)
        self.rec.write(keys.health(run, "recorder"), health)


def run(args: argparse.Namespace) -> int:
    return runner.run(args, "recorder", main)
