"""``zflock record --run RUN --out FILE [SCENARIO]``: record a run's whole key space to MCAP.

Without SCENARIO it asks the run's world for it (``nodes.spec``): the file's metadata holds the
scenario the world runs. Subscribes to ``zflock/<run>/**`` (one FIFO channel, drained in a
loop), validates every sample with ``protocol.Intake`` and ``nodes.plausibility.Plausible`` and
writes it with ``Recorder.write`` (its bytes as they travelled) or, if it fails, with
``Recorder.write_invalid`` (counted per reason and per sender, logged, kept raw: nothing
received is lost). A "done" or "aborted" followed by more odometry was not the world's: the
recording goes on. Declares the ``alive/recorder`` token once subscribed, so that a world waiting for it
knows recording has begun. Finishes the file on SIGTERM/SIGINT, or once the world says done or
aborted, the key space has been quiet for ``QUIET_S`` (the robots' last health reports) and the
world's liveliness token is gone (its last health is in; it is exiting), or DRAIN_MAX_S after.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import zenoh

from zflock import keys, protocol
from zflock.config import load_scenario
from zflock.errors import ProtocolError
from zflock.nodes import runner, spec
from zflock.nodes.plausibility import Plausible, claimed_robot
from zflock.nodes.runner import Node, Stopped, run_id
from zflock.recording import Recorder, RunInfo
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session

QUIET_S = 0.5  # after done: stop once nothing arrived for this long ...
DRAIN_MAX_S = 10.0  # ... or this long after done at most
CHANNEL = 1 << 20  # samples the channel holds while the writer catches up (back-pressure beyond)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="built-in name or TOML path for the metadata (default: ask the run's world)")
    p.add_argument("--run", required=True, type=run_id, help="run id")
    p.add_argument("--out", required=True, type=Path, help="MCAP file to write")
    spec.add_start_timeout(p)
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


def main(conf: zenoh.Config, args: argparse.Namespace, node: Node) -> int:
    with open_session(conf) as session:
        if args.scenario is None:
            scn, _ = spec.fetch(session, args.run, robot=None, timeout_s=args.start_timeout, stop=node.stop, drops=node.drops)
        else:
            scn = load_scenario(args.scenario)
        with Recorder(args.out, RunInfo.for_scenario(scn, args.run, scn.runtime.mode)) as rec:
            tape = Tape(rec, protocol.Intake(args.run, scn.robots, len(scn.obstacles)), node, Plausible(scn))
            sub = session.declare_subscriber(keys.everything(args.run), zenoh.handlers.FifoChannel(CHANNEL))
            world = session.liveliness().declare_subscriber(keys.alive_node(args.run, "world"), node.drops.guard(tape.on_world, "world_alive"), history=True)
            token = session.liveliness().declare_token(keys.alive_node(args.run, "recorder"))
            node.log.info("recording run %s to %s", args.run, args.out)
            try:
                tape.follow(sub)
            except Stopped:
                pass
            while (sample := sub.try_recv()) is not None:  # what is already here goes in too
                tape.record(sample)
            token.undeclare()
            world.undeclare()
            tape.close()
            node.log.info("recorded %d messages (%d invalid) to %s", tape.counters["recorded"], tape.counters["invalid"], args.out)
    return 130 if node.stop.requested and tape.done_at is None else 0


class Tape:
    """Every sample of the run into the recording: valid ones as they travelled, the rest raw."""

    def __init__(self, rec: Recorder, intake: protocol.Intake, node: Node, plausible: Plausible) -> None:
        self.rec = rec
        self.intake = intake
        self.plausible = plausible
        self.node = node
        self.counters = {"recorded": 0, "invalid": 0}
        self.last: protocol.WorldStatus | None = None
        self.done_at: float | None = None
        self.world_present = False  # the world's liveliness token (set from a Zenoh callback)

    def on_world(self, sample: zenoh.Sample) -> None:
        self.world_present = sample.kind == zenoh.SampleKind.PUT

    def record(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        try:
            msg = self.intake.take(key, payload)
            self.plausible.check(msg)
        except ProtocolError as exc:
            self.rec.write_invalid(key, str(exc), payload, time.time_ns())
            self.counters["invalid"] += 1
            self.node.drops.count(f"invalid_{exc.reason}", f"{key[:200]}: {exc}", sender=claimed_robot(key, self.plausible.robots))
            return
        self.rec.write(key, msg, payload)
        self.counters["recorded"] += 1
        if self.done_at is not None and type(msg) is protocol.Odometry:  # the world still runs: that end was a lie
            self.node.drops.count("status_contradicted", f"odometry of tick {msg.tick} after {self.last.state if self.last else '?'}")
            self.done_at = None
        if type(msg) is protocol.WorldStatus:
            self.last = msg
            if msg.state in ("done", "aborted") and self.done_at is None:
                self.done_at = time.monotonic()
                self.node.log.info("world %s at tick %d; draining", msg.state, msg.tick)

    def follow(self, sub: zenoh.Subscriber) -> None:
        """Record until a stop, or until the key space has been quiet for QUIET_S after the world's end."""
        stop = self.node.stop
        quiet_since = time.monotonic()
        while not stop.requested:
            sample = sub.try_recv()
            if sample is None:
                now = time.monotonic()
                if self.done_at is None:
                    sample = stop.recv(sub)
                elif (now - quiet_since >= QUIET_S and not self.world_present) or now - self.done_at >= DRAIN_MAX_S:
                    return
                else:
                    time.sleep(0.01)  # draining after done: bounded poll until quiet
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
