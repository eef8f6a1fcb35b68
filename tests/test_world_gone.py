"""A lost world is waited out: robots brake and wait ``runtime.run_timeout``, then end "world gone".

- ``Ending``'s rules on their own (no I/O): a confirmed DELETE starts a wait, not an end; an
  accepted odometry ends the wait; only run_timeout without a world ends the run; an aborted
  world still ends it at once; a stranger's DELETE or status (the world's token still there) ends
  nothing.
- Real processes: a realtime world SIGKILLed mid-run; its robots keep their control loop and
  command the braking command, stay up for run_timeout, then exit 0 saying "world gone".
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import time

import msgspec
import zenoh
from helpers import CLI, client_conf, free_port, stop_all, until, with_runtime, write_scenario

from zflock import keys, protocol
from zflock.agent.brain import BRAKE_S, braking
from zflock.agent.ending import Ending
from zflock.config import load_scenario
from zflock.nodes.runner import Drops

LOG = logging.getLogger("test_world_gone")


def _status(scn, state: str, tick: int) -> protocol.WorldStatus:
    ticks = scn.ticks
    return protocol.WorldStatus(run="r", tick=tick, t_ns=round(tick * scn.timing.dt * 1e9), state=state, ticks=ticks, alive=[0])


def test_a_lost_world_is_waited_for_run_timeout_and_an_abort_still_ends_at_once():
    """Mutants killed: DELETE confirmed -> finished at once (the old exit), a wait that never
    expires, expiry measured from the wrong time, back() not ending the wait, an abort waited out,
    a stranger's DELETE (world token there) starting a wait."""
    scn = with_runtime(load_scenario("paper-free"), run_timeout=5.0)
    drops = Drops(LOG)
    e = Ending(scn, drops)
    e.world_gone()
    e.confirm(True, 10.0)  # a stranger's token went; the world's is there
    assert not e.waiting and not e.finished and drops.counters["status_unconfirmed"] == 1
    e.world_gone()
    e.confirm(False, 10.0)
    assert e.waiting and not e.finished and e.waits == 1
    e.expire(14.9)
    assert not e.finished, "within run_timeout a lost world is waited for"
    e.back()
    e.expire(100.0)
    assert not e.waiting and not e.finished, "an odometry ended the wait"
    e.world_gone()
    e.confirm(False, 200.0)
    e.lose(203.0)  # silence noticed later changes nothing: the wait began at 200
    e.expire(204.9)
    assert not e.finished
    e.expire(205.0)
    assert e.finished == "world gone" and e.waits == 2
    aborted = Ending(scn, Drops(LOG))
    assert aborted.status(_status(scn, "aborted", 7), own_tick=7)
    aborted.confirm(False, 0.0)
    assert aborted.finished == "world aborted" and not aborted.waiting, "an abort ends the run as before"


def test_braking_command_takes_v_and_w_to_zero_within_the_limits():
    scn = load_scenario("paper-free")
    assert braking(0.8, -0.2, scn) == (-0.8 / BRAKE_S, 0.2 / BRAKE_S)
    tight = msgspec.structs.replace(scn, limits=msgspec.structs.replace(scn.limits, u_max=0.5, tau_max=0.1))
    assert braking(0.8, -0.2, tight) == (-0.5, 0.1) and braking(0.0, 0.0, tight) == (0.0, 0.0)


def test_robots_of_a_killed_realtime_world_brake_wait_run_timeout_then_end_world_gone(tmp_path):
    """Mutants killed: robots that exit on the world's DELETE, that stop commanding (no control
    loop), that keep the law instead of braking, that never end (run_timeout ignored)."""
    run_timeout = 6.0
    scn = load_scenario("paper-free", robots=2)
    path = write_scenario(tmp_path / "rt.toml", scn, duration=1000.0, mode="realtime", run_timeout=run_timeout)
    ep = f"tcp/127.0.0.1:{free_port()}"
    logs = {n: open(tmp_path / f"{n}.log", "wb") for n in ("router", "world", "robot0", "robot1")}

    def start(name: str, *argv: str) -> subprocess.Popen:
        return subprocess.Popen([*CLI, *argv], stdout=logs[name], stderr=subprocess.STDOUT)

    procs: list[subprocess.Popen] = []
    try:
        procs.append(start("router", "router", "-l", ep))
        until(lambda: "listening on" in (tmp_path / "router.log").read_text(), 60, "the router")
        robots = [start(f"robot{i}", "agent", str(path), "--run", "gone", "--id", str(i), "-e", ep) for i in range(2)]
        procs += robots
        world = start("world", "world", str(path), "--run", "gone", "--no-recorder", "-e", ep)
        procs.append(world)
        dec = protocol.decoder()
        with zenoh.open(client_conf(ep)) as s:
            odoms = s.declare_subscriber(keys.odom("gone", 0), zenoh.handlers.FifoChannel(100000))
            cmds = s.declare_subscriber(keys.cmd("gone", 0), zenoh.handlers.FifoChannel(100000))
            last_odom: list[protocol.Odometry] = []

            def odom_past(tick: int) -> bool:
                while (x := odoms.try_recv()) is not None:
                    last_odom.append(dec.decode(x.payload.to_bytes()))
                return bool(last_odom) and last_odom[-1].tick > tick

            until(lambda: odom_past(100), 90, "robot 0's odometry past tick 100")
            os.kill(world.pid, signal.SIGKILL)
            killed = time.monotonic()
            world.wait()
            odom_past(0)
            last = last_odom[-1]
            while cmds.try_recv() is not None:  # what robot 0 commanded before the kill
                pass

            def braked() -> list[protocol.Command]:
                out = []
                while (x := cmds.try_recv()) is not None:
                    c = dec.decode(x.payload.to_bytes())
                    if c.neighbours == [] and c.tick == last.tick:
                        out.append(c)
                return out

            got = until(braked, 10, "robot 0 commanding while its world is gone")
            u, tau = braking(last.v, last.w, load_scenario(path))
            assert (got[-1].u, got[-1].tau) == (u, tau), f"braking from v {last.v}, w {last.w}: {got[-1]}"
            # Up for run_timeout (less what the DELETE and the confirming query take), then gone.
            until(lambda: time.monotonic() - killed > run_timeout - 1.5 or any(p.poll() is not None for p in robots), run_timeout + 5, "")
            early = {i: p.poll() for i, p in enumerate(robots) if p.poll() is not None}
            assert not early, f"robots exited within run_timeout {run_timeout} s of the world's death: {early}"
            codes = [p.wait(timeout=run_timeout + 15) for p in robots]
            waited = time.monotonic() - killed
    finally:
        stop_all(*procs)
        for f in logs.values():
            f.close()
    assert codes == [0, 0], f"exit codes {codes}"
    assert run_timeout - 1.5 < waited < run_timeout + 10, f"robots ended {waited:.1f} s after the world's death (run_timeout {run_timeout})"
    for i in range(2):
        text = (tmp_path / f"robot{i}.log").read_text()
        assert "world lost at tick" in text and "exit at tick" in text and ": world gone;" in text, text[-1500:]
        assert "'world_wait': 1" in text and "'brake_steps': " in text, text[-800:]
