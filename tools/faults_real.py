"""The fault campaign's process and network rows (``zflock faults --processes``): real runs, real faults.

A row is a whole lockstep run of the study in real processes, the fault applied at
``FAULT_AT_S`` of simulated time (read from the world's checkpoint):

- ``robot``: robot 7 SIGKILLed, started again ``ROBOT_BACK_S`` wall seconds later (as a user
  would, ``zflock agent --id 7 --run RUN -e ENDPOINT``); the world brakes it meanwhile;
- ``world`` / ``recorder``: SIGKILLed; ``zflock run`` starts it again (``tools.supervise``): the
  world from its checkpoint, the recorder into the run's next part;
- ``netns``: robots 10-14 on a host of their own (a network namespace, ``tools.netns``), cut off
  by nftables for S wall seconds, world link included. With BLOCK (lockstep) the router holds
  every publisher up until the Zenoh lease (10 s) closes the cut links, so the whole flock stalls;
  ``runtime.robot_timeout`` is set to NETNS_ROBOT_TIMEOUT_S for these rows, or the world would
  declare the robots it could still reach dead too (seen at the default 10 s: every robot braked,
  the world's own link closed). Past the lease the world goes on without the cut robots (braked);
  healed, they rejoin.

Its goals come from the run's recording (``zflock analyze``), as any run's.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from zflock.config import Scenario, to_toml
from zflock.errors import CheckpointError, LaunchError
from zflock.world import checkpoint

FAULT_AT_S = 20.0
ROBOT_VICTIM = 7
ROBOT_BACK_S = 5.0
CUT_OFF = [10, 11, 12, 13, 14]
CLI = [sys.executable, "-m", "zflock.tools.cli"]
NETNS_ROBOT_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class ProcessLevel:
    name: str
    kind: str  # robot | world | recorder | netns
    seconds: float = 0.0  # netns: how long the host is cut off [wall s]


PROCESS_LEVELS = [
    ProcessLevel(f"robot {ROBOT_VICTIM} killed, restarted {ROBOT_BACK_S:g} s later", "robot"),
    ProcessLevel("world killed, restarted from its checkpoint", "world"),
    ProcessLevel("recorder killed, restarted (a second part)", "recorder"),
    *(ProcessLevel(f"network partition {s:g} s, 5 of 15 (netns, world link too)", "netns", s) for s in (5, 15, 60)),
]


def netns_unavailable() -> str:
    from zflock.tools.netns import available

    return available()


def _tick(ckpt: Path, run: str, scn: Scenario) -> int:
    try:
        return checkpoint.read(ckpt, run, scn, scn.ticks)[0]
    except CheckpointError:
        return -1


def _until(cond, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout_s
    while (v := cond()) is None or v is False:
        if time.monotonic() > deadline or (proc is not None and proc.poll() is not None):
            raise LaunchError(f"campaign: gave up waiting for {what}")
        time.sleep(0.02)  # bounded poll of a file another process writes
    return v


def _children(pid: int) -> list[tuple[int, list[str]]]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append((int(d.name), (d / "cmdline").read_bytes().decode().split("\0")))
            except (OSError, IndexError, ValueError):
                continue
    return out


def _node(launcher: int, sub: str, rid: int | None = None) -> tuple[int, list[str]] | None:
    for pid, argv in _children(launcher):
        if len(argv) > 3 and argv[3] == sub and (rid is None or argv[argv.index("--id") + 1] == str(rid)):
            return pid, argv
    return None


def _analysed(path: Path) -> dict:
    from zflock.tools.analysis.report import analyze  # loaded once a row has run

    return json.loads(msgspec.json.encode(analyze(path).as_json()))


def launcher_row(scn: Scenario, kind: str, work: Path) -> dict:
    """A ``zflock run`` of ``scn`` with its robot, world or recorder killed at FAULT_AT_S; the run's JSON."""
    path = work / "scenario.toml"
    path.write_text(to_toml(scn))
    out = work / "out"
    err = open(work / "launcher.err", "wb")
    launcher = subprocess.Popen([*CLI, "run", str(path), "--out", str(out), "--json"], stdout=subprocess.PIPE, stderr=err)
    extra: subprocess.Popen | None = None
    try:
        folder = _until(lambda: next(iter(out.iterdir()), None) if out.exists() else None, 120, "the run folder", launcher)
        at = round(FAULT_AT_S / scn.timing.dt)
        _until(lambda: _tick(folder / "world.ckpt", folder.name, scn) >= at, 3600, f"tick {at}", launcher)
        sub, rid = {"robot": ("agent", ROBOT_VICTIM), "world": ("world", None), "recorder": ("record", None)}[kind]
        pid, argv = _until(lambda: _node(launcher.pid, sub, rid), 30, f"the {sub} process", launcher)
        os.kill(pid, signal.SIGKILL)
        if kind == "robot":
            time.sleep(ROBOT_BACK_S)  # the fault's length: a robot away for this long, then started by hand
            endpoint = argv[argv.index("-e") + 1]
            extra = subprocess.Popen([*CLI, "agent", "--run", folder.name, "--id", str(rid), "-e", endpoint],
                                     stdout=open(work / "robot-again.log", "wb"), stderr=subprocess.STDOUT)
        stdout, _ = launcher.communicate(timeout=7200)
    finally:
        # zflock run stops its nodes (an interrupted campaign too); killed, they die with it (PR_SET_PDEATHSIG)
        _stop([p for p in (launcher, extra) if p is not None], 60)
    if launcher.returncode != 0:
        raise LaunchError(f"campaign: zflock run exited {launcher.returncode}; see {work / 'launcher.err'}")
    return json.loads(stdout)


def netns_row(scn: Scenario, seconds: float, work: Path) -> dict:
    """Robots CUT_OFF on host B, cut off for ``seconds`` wall seconds at FAULT_AT_S; the recording's analysis."""
    from zflock.tools.netns import Hosts

    path = work / "scenario.toml"
    scn = msgspec.structs.replace(scn, runtime=msgspec.structs.replace(scn.runtime, robot_timeout=NETNS_ROBOT_TIMEOUT_S))
    path.write_text(to_toml(scn))
    run, ckpt, mcap = "campaign", work / "world.ckpt", work / "run.mcap"
    hosts = Hosts()
    procs: list[subprocess.Popen] = []

    def start(host: str, name: str, *argv: str) -> subprocess.Popen:
        p = subprocess.Popen([*hosts.exec_argv(host), *CLI, *argv], stdout=open(work / f"{name}.log", "wb"), stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        hosts.add("a")
        hosts.add("b")
        ep = hosts.endpoint("a")
        start("a", "router", "router", "-l", ep)
        _until(lambda: "listening on" in (work / "router.log").read_text(errors="replace"), 60, "the router")
        rec = start("a", "recorder", "record", "--run", run, "-e", ep, "--out", str(mcap))
        for i in range(scn.robots):
            start("b" if i in CUT_OFF else "a", f"robot{i}", "agent", "--run", run, "--id", str(i), "-e", ep)
        world = start("a", "world", "world", str(path), "--run", run, "-e", ep, "--checkpoint", str(ckpt))
        at = round(FAULT_AT_S / scn.timing.dt)
        _until(lambda: _tick(ckpt, run, scn) >= at, 3600, f"tick {at}", world)
        hosts.cut("b")
        try:
            time.sleep(seconds)  # the fault's length: the host is off the network this long
        finally:
            hosts.heal("b")
        if world.wait(timeout=7200) != 0 or rec.wait(timeout=120) != 0:
            raise LaunchError(f"campaign: world or recorder failed; see {work}")
    finally:
        _stop(procs, 15)
        hosts.remove()
    return _analysed(mcap)


def _stop(procs: list[subprocess.Popen], timeout_s: float) -> None:
    """SIGTERM every one still running, then SIGKILL whichever has not ended ``timeout_s`` later; all reaped."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def run_row(scn: Scenario, level: ProcessLevel) -> dict:
    """``{"doc": the run's analysis, "wall_s"}``, or ``{"error": why, "logs": where they were kept}``
    for a run that did not end well (its folder is kept then; a good run's is removed)."""
    work = Path(tempfile.mkdtemp(prefix="zflock-faults-"))
    t0 = time.perf_counter()
    try:
        doc = netns_row(scn, level.seconds, work) if level.kind == "netns" else launcher_row(scn, level.kind, work)
    except (LaunchError, subprocess.SubprocessError, OSError, ValueError) as exc:
        return {"error": str(exc), "logs": str(work), "wall_s": round(time.perf_counter() - t0, 1)}
    shutil.rmtree(work, ignore_errors=True)
    return {"doc": doc, "wall_s": round(time.perf_counter() - t0, 1)}
