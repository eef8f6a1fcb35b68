"""The run's scenario over Zenoh: the world serves it, robots and the recorder fetch it.

The world declares a queryable on ``keys.scenario(run)`` (the zenoh-python ``z_queryable``
shape) and answers every ``get`` with a ``RunSpec``: the scenario as TOML, and with ``?id=I``
robot I's true state now (X_0 before the run starts). So ``zflock agent --id I --run RUN -e
ENDPOINT`` needs no file on its machine, and a robot that rejoins mid-run subscribes where its
body is. A node started before the world keeps asking (bounded by its timeout) until it answers.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Callable

import zenoh

from zflock import config, keys, protocol
from zflock.config import Scenario
from zflock.errors import LaunchError, ProtocolError, ScenarioError
from zflock.layouts import State
from zflock.nodes.runner import Drops, Stopped, StopSignals

ASK_EVERY_S = 0.2  # a node waiting for the world asks this often
REPLY_TIMEOUT_S = 2.0  # one get's wait for the world's answer


def add_start_timeout(p: argparse.ArgumentParser) -> None:
    """``--start-timeout S`` of a node that may ``fetch`` its scenario (robot, recorder)."""
    p.add_argument(
        "--start-timeout", type=float, default=120.0, metavar="S",
        help="without SCENARIO: give up if no world of the run answers within S wall seconds (default 120)",
    )


def start_of(state: State, i: int) -> protocol.Start:
    """Robot ``i``'s row of the flock's ``state``, as the wire carries it."""
    return protocol.Start(
        id=i, x=float(state.x[i]), y=float(state.y[i]), theta=float(state.theta[i]), v=float(state.v[i]), w=float(state.w[i])
    )


def serve(session: zenoh.Session, run: str, scn: Scenario, current_state: Callable[[], State], drops: Drops) -> zenoh.Queryable:
    """Answer ``get keys.scenario(run)[?id=I]`` with the run's RunSpec; bad parameters are counted drops.

    ``current_state()`` is the flock's true state now; it is called on a Zenoh thread, so it must
    return a State that the world no longer changes (the world replaces its state, never edits it).
    """
    text = config.to_toml(scn)  # once: every answer carries the same scenario
    key = keys.scenario(run)
    n, mode = scn.robots, scn.runtime.mode

    def on_query(query: zenoh.Query) -> None:
        asked = query.parameters.get("id")
        rid: int | None = None
        if asked is not None:
            if not asked.isdigit() or int(asked) >= n:
                drops.count("spec_bad_id", f"?id={asked!r}")
                query.reply_err(f"no robot {asked!r} in this run (0..{n - 1})".encode())
                return
            rid = int(asked)
        spec = protocol.RunSpec(run=run, tick=0, t_ns=0, scenario=text, mode=mode, start=[] if rid is None else [start_of(current_state(), rid)])
        query.reply(key, protocol.encode(spec))

    return session.declare_queryable(key, drops.guard(on_query, "spec_query"))


def fetch(
    session: zenoh.Session, run: str, *, robot: int | None, timeout_s: float, stop: StopSignals, drops: Drops
) -> tuple[Scenario, protocol.Start | None]:
    """Ask the world for the run's scenario (and ``robot``'s start) until it answers or ``timeout_s`` passes.

    Each process parses the scenario once, here. LaunchError when no world answered in time;
    a reply that fails validation is a counted drop and the node asks again.
    """
    selector = keys.scenario(run) + ("" if robot is None else f"?id={robot}")
    intake = protocol.Intake(run)
    deadline = time.monotonic() + timeout_s
    pause = threading.Event()
    while True:
        for reply in session.get(selector, timeout=REPLY_TIMEOUT_S):
            if reply.ok is None:
                drops.count("spec_refused", reply.err.payload.to_bytes().decode(errors="replace"))
                continue
            try:
                spec = intake.take(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                scn = config.parse_scenario(spec.scenario, f"run {run}'s scenario")
            except (ProtocolError, ScenarioError) as exc:
                drops.count("spec_invalid", str(exc))
                continue
            if robot is not None and [s.id for s in spec.start] != [robot]:
                drops.count("spec_wrong_robot", f"asked for robot {robot}, got {[s.id for s in spec.start]}")
                continue
            return scn, spec.start[0] if spec.start else None
        if stop.requested:
            raise Stopped(stop.signum)
        if time.monotonic() > deadline:
            raise LaunchError(f"no world of run {run} answered on {selector} within {timeout_s:g} s")
        pause.wait(ASK_EVERY_S)  # the world is not up yet: ask again shortly
