"""``zflock record --run RUN --out FILE SCENARIO``: record a run's whole key space to MCAP.

Subscribes to ``zflock/<run>/**`` (one FIFO channel, drained in a loop), validates every sample
with ``protocol.decode`` and writes it with ``Recorder.write`` (its bytes as they travelled) or,
if it fails, with ``Recorder.write_invalid`` (counted, logged, kept raw: nothing received is
lost). Declares the ``alive/recorder`` token once subscribed, so that a world waiting for it
knows recording has begun. Finishes the file on SIGTERM/SIGINT, or once the world says done or
aborted and the key space has been quiet for ``QUIET_S`` (the robots' last health reports).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import zenoh

from zflock import keys, protocol
from zflock.config import load_scenario
from zflock.errors import ProtocolError
from zflock.recording import Recorder, RunInfo
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, open_session, zenoh_config
from zflock.nodes.runner import Drops, Stopped, StopSignals, run_id, setup_logging

QUIET_S = 0.5  # after done: stop once nothing arrived for this long ...
DRAIN_MAX_S = 10.0  # ... or this long after done at most
CHANNEL = 1 << 20  # samples the channel holds while the writer catches up (back-pressure beyond)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="built-in scenario name or TOML path (recorded in the file's metadata)")
    p.add_argument("--run", required=True, type=run_id, help="run id")
    p.add_argument("--out", required=True, type=Path, help="MCAP file to write")
    add_zenoh_arguments(p, connect=[DEFAULT_ROUTER])


def main(conf: zenoh.Config, args: argparse.Namespace, stop: StopSignals) -> int:
    log = setup_logging("recorder")
    scn = load_scenario(args.scenario)
    run = args.run
    drops = Drops(log)
    dec = protocol.decoder()
    n = scn.robots
    counters = {"recorded": 0, "invalid": 0}
    with open_session(conf) as session, Recorder(args.out, RunInfo.for_scenario(scn, run, scn.runtime.mode)) as rec:

        def record(sample: zenoh.Sample) -> protocol.Message | None:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            try:
                msg = protocol.decode(dec, payload, run=run, robots=n)
            except ProtocolError as exc:
                rec.write_invalid(key, str(exc), payload, time.time_ns())
                counters["invalid"] += 1
                drops.count("invalid", f"{key}: {exc}")
                return None
            rec.write(key, msg, payload)
            counters["recorded"] += 1
            return msg

        sub = session.declare_subscriber(keys.everything(run), zenoh.handlers.FifoChannel(CHANNEL))
        token = session.liveliness().declare_token(keys.alive_node(run, "recorder"))
        log.info("recording run %s to %s", run, args.out)
        last: protocol.WorldStatus | None = None
        done_at: float | None = None
        quiet_since = time.monotonic()
        try:
            while not stop.requested:
                sample = sub.try_recv()
                if sample is None:
                    now = time.monotonic()
                    if done_at is None:
                        sample = stop.recv(sub)
                    elif now - quiet_since >= QUIET_S or now - done_at >= DRAIN_MAX_S:
                        break
                    else:
                        time.sleep(0.01)  # draining after done: bounded poll until quiet
                        continue
                quiet_since = time.monotonic()
                msg = record(sample)
                if type(msg) is protocol.WorldStatus:
                    last = msg
                    if msg.state in ("done", "aborted") and done_at is None:
                        done_at = time.monotonic()
                        log.info("world %s at tick %d; draining", msg.state, msg.tick)
        except Stopped:
            pass
        while (sample := sub.try_recv()) is not None:  # what is already here goes in too
            record(sample)
        token.undeclare()
        tick, t_ns = (last.tick, last.t_ns) if last else (0, 0)
        rec.write(keys.health(run, "recorder"), protocol.Health(run=run, tick=tick, t_ns=t_ns, node="recorder", counters=counters))
        log.info("recorded %d messages (%d invalid) to %s", counters["recorded"], counters["invalid"], args.out)
    return 130 if stop.requested and done_at is None else 0


def run(args: argparse.Namespace) -> int:
    stop = StopSignals()
    return main(zenoh_config(args), args, stop)
