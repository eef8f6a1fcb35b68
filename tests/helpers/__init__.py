"""Helpers the test files share (one copy each): free ports, bounded polling, the zflock CLI as a
process, "record a sim", "shorten a scenario", reading a recording back, and /proc inspection.

Import as ``from helpers import ...`` (pytest puts ``tests/`` on ``sys.path``).
"""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import zenoh
from mcap.reader import make_reader

from zflock import protocol
from zflock.config import Scenario, to_toml

CLI = [sys.executable, "-m", "zflock.tools.cli"]


# --------------------------------------------------------------------------- ports and polling


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def until(cond: Callable[[], Any], timeout_s: float, what: str, step: Callable[[], Any] | None = None, interval_s: float = 0.02) -> Any:
    """Poll ``cond`` (calling ``step`` between polls) until it returns something truthy; that value.

    Bounded: raises AssertionError naming ``what`` after ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s: {what}")
        if step:
            step()
        time.sleep(interval_s)


def recv_within(sub: zenoh.Subscriber, timeout_s: float) -> zenoh.Sample | None:
    """The next sample of ``sub`` within ``timeout_s`` (bounded poll), else None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return s
        time.sleep(0.002)
    return None


def client_conf(endpoint: str) -> zenoh.Config:
    """A Zenoh client of ``endpoint`` with zflock's defaults (multicast off), as ``zflock run`` builds it."""
    from zflock.tools.launcher import client_config

    return client_config(endpoint)


# --------------------------------------------------------------------------- the CLI as a process


def zflock(*args: str, cwd: Path | None = None, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """``zflock ARGS`` as a real process (the installed package), output captured as text."""
    return subprocess.run([*CLI, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, check=False, env=env)


# --------------------------------------------------------------------------- scenarios and sim recordings


def lasting(scn: Scenario, seconds: float, **timing: Any) -> Scenario:
    """``scn`` with another duration (and optionally dt)."""
    return msgspec.structs.replace(scn, timing=msgspec.structs.replace(scn.timing, duration=seconds, **timing))


def with_runtime(scn: Scenario, **runtime: Any) -> Scenario:
    return msgspec.structs.replace(scn, runtime=msgspec.structs.replace(scn.runtime, **runtime))


def write_scenario(path: Path, scn: Scenario, duration: float | None = None, **runtime: Any) -> Path:
    """``scn`` (optionally shortened, with runtime settings changed) as a TOML file at ``path``."""
    if duration is not None:
        scn = lasting(scn, duration)
    if runtime:
        scn = with_runtime(scn, **runtime)
    path.write_text(to_toml(scn))
    return path


def record_sim(scn: Scenario, path: Path, run: str = "sim", **kw: Any):
    """``world.sim.simulate(scn)`` recorded to ``path`` by a real ``Recorder``; the SimResult."""
    from zflock.recording import Recorder, RunInfo
    from zflock.world.sim import simulate

    with Recorder(path, RunInfo.for_scenario(scn, run, "sim")) as rec:
        return simulate(scn, recorder=rec, run=run, **kw)


def read_recording(path: Path) -> dict[str, list[protocol.Message]]:
    """Every message of every channel but the scene, decoded, with the plain mcap reader (leaf after zflock/<run>/ -> messages)."""
    dec = protocol.decoder()
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            leaf = channel.topic.split("/", 2)[2]
            if leaf.startswith("viz/") or leaf == "_invalid":
                continue
            out[leaf].append(dec.decode(message.data))
    return out


def by_tick(msgs: list) -> dict[int, dict[int, protocol.Message]]:
    """tick -> robot id -> message."""
    table: dict[int, dict[int, protocol.Message]] = defaultdict(dict)
    for m in msgs:
        table[m.tick][m.id] = m
    return table


# --------------------------------------------------------------------------- processes (/proc, no psutil)


def _stat_fields(pid: int) -> list[str]:
    return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()


def children_of(pid: int) -> list[int]:
    """Direct children of ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int(_stat_fields(int(d.name))[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


def cmdline(pid: int) -> list[str]:
    try:
        return (Path("/proc") / str(pid) / "cmdline").read_bytes().decode().split("\0")
    except OSError:
        return []


def nice_of(pid: int) -> int:
    return int(_stat_fields(pid)[16])


def alive(pid: int) -> bool:
    """Running (a zombie is dead: it only waits for its parent to reap it)."""
    try:
        return _stat_fields(pid)[0] != "Z"
    except OSError:
        return False


def processes_mentioning(text: str) -> list[int]:
    return [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit() and text in " ".join(cmdline(int(d.name))) and alive(int(d.name))]


def stop_all(*procs: subprocess.Popen | None) -> None:
    """Kill and reap whatever of ``procs`` still runs (a test's ``finally``)."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait()
