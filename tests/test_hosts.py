"""Robots on many hosts: every node in its own network namespace with its own address.

- The compose topology: router, world, recorder and each robot on its own "host" (a namespace
  with one veth into a bridge in a hub namespace, 10.77.0.0/24, all made here and removed after).
- Two hosts each with its own router, the routers meshed: world, recorder and robots 0..6 on
  host A behind router A; robots 7..14 on host B behind router B, which connects to router A.

A short lockstep paper-free run must equal ``zflock sim`` (default suite, as root); the full
paper study must meet its goals (slow). Needs root and iproute2, else skips saying so.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from helpers import CLI, write_scenario
from test_runtime import check_equals_sim, goals_failed

from zflock.config import load_scenario
from zflock.recording import open_recording
from zflock.tools.netns import Hosts


@pytest.fixture
def hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 (ip netns, veth, bridge)")
    try:
        h = Hosts()
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"network namespaces unavailable: {exc.stderr.decode(errors='replace')}")
    try:
        yield h
    finally:
        h.remove()


class Nodes:
    """zflock node processes, each inside a namespace, logs in ``folder``."""

    def __init__(self, hosts: Hosts, folder: Path) -> None:
        self.hosts, self.folder, self.procs = hosts, folder, []

    def start(self, host: str, name: str, *argv: str) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "wb")
        p = subprocess.Popen(["ip", "netns", "exec", self.hosts.ns[host], *CLI, *argv], stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")[-2000:]

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 10
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _wait_world_and_recorder(nodes: Nodes, world: subprocess.Popen, rec: subprocess.Popen, timeout_s: float) -> None:
    assert world.wait(timeout=timeout_s) == 0, nodes.log("world")
    assert rec.wait(timeout=60) == 0, nodes.log("recorder")


def every_node_on_its_own_host(hosts: Hosts, tmp_path: Path, scenario: Path, timeout_s: float) -> Path:
    scn = load_scenario(scenario)
    for name in ("router", "world", "recorder", *(f"robot{i}" for i in range(scn.robots))):
        hosts.add(name)
    ep, mcap, nodes = hosts.endpoint("router"), tmp_path / "run.mcap", Nodes(hosts, tmp_path)
    try:
        nodes.start("router", "router", "router", "-l", ep)
        rec = nodes.start("recorder", "recorder", "record", "--run", "hosts", "-e", ep, "--out", str(mcap))
        for i in range(scn.robots):
            nodes.start(f"robot{i}", f"robot{i}", "agent", "--run", "hosts", "--id", str(i), "-e", ep)
        world = nodes.start("world", "world", "world", str(scenario), "--run", "hosts", "-e", ep)
        _wait_world_and_recorder(nodes, world, rec, timeout_s)
    finally:
        nodes.stop()
    return mcap


def two_hosts_two_routers(hosts: Hosts, tmp_path: Path, scenario: Path, timeout_s: float) -> Path:
    scn = load_scenario(scenario)
    hosts.add("a")
    hosts.add("b")
    ep_a, ep_b, mcap, nodes = hosts.endpoint("a"), hosts.endpoint("b"), tmp_path / "run.mcap", Nodes(hosts, tmp_path)
    on_b = range(scn.robots // 2, scn.robots)
    try:
        nodes.start("a", "router-a", "router", "-l", ep_a)
        nodes.start("b", "router-b", "router", "-l", ep_b, "-e", ep_a)  # the mesh: router B dials router A
        rec = nodes.start("a", "recorder", "record", "--run", "mesh", "-e", ep_a, "--out", str(mcap))
        for i in range(scn.robots):
            nodes.start("b" if i in on_b else "a", f"robot{i}", "agent", "--run", "mesh", "--id", str(i), "-e", ep_b if i in on_b else ep_a)
        world = nodes.start("a", "world", "world", str(scenario), "--run", "mesh", "-e", ep_a)
        _wait_world_and_recorder(nodes, world, rec, timeout_s)
    finally:
        nodes.stop()
    return mcap


TOPOLOGIES = {"own-host-each": every_node_on_its_own_host, "two-routers-meshed": two_hosts_two_routers}


@pytest.mark.netns
@pytest.mark.parametrize("topology", list(TOPOLOGIES))
def test_lockstep_on_many_hosts_equals_sim(hosts, tmp_path, topology):
    path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free"), duration=2.0)
    mcap = TOPOLOGIES[topology](hosts, tmp_path, path, timeout_s=300)
    assert not open_recording(mcap).truncated
    check_equals_sim(load_scenario(path), [mcap.parent], f"paper-free 2 s, {topology}")


@pytest.mark.slow
@pytest.mark.netns
@pytest.mark.timeout(1200)  # the 100 s study, 18 processes on 2 cores, then its analysis
# Both topologies meet the goals at full length (~4.5 min each); CI's 45-minute budget runs the
# meshed one, the harder case (every state crosses two routers); the default suite runs both
# for 2 s against zflock sim. Both: ZFLOCK_ALL_TOPOLOGIES=1 python -m pytest -m slow tests/test_hosts.py
@pytest.mark.parametrize("topology", list(TOPOLOGIES) if os.environ.get("ZFLOCK_ALL_TOPOLOGIES") else ["two-routers-meshed"])
def test_the_paper_free_study_on_many_hosts_meets_its_goals(hosts, tmp_path, topology):
    from zflock.tools import analyze

    path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free"))
    mcap = TOPOLOGIES[topology](hosts, tmp_path, path, timeout_s=900)
    g = analyze.analyze(mcap).as_json()
    assert not goals_failed(g), f"paper-free, {topology}: {goals_failed(g)}"
