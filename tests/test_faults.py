"""Fault injection: lost messages.

- Default run: a realtime flock whose robots each drop 30 % of the state messages they receive
  (``zflock run --drop-states 0.3``: seeded, inside the robot before the brain sees them, as a
  lossy radio would) still meets every flocking goal.
- ``netns`` (root, ``ip netns`` + nftables; slow): the robots run in their own network namespace
  whose link to the router's namespace drops packets at random (``numgen random`` nftables rule).
  Zenoh over TCP retransmits, so lockstep stays exactly the simulator and realtime meets its goals.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from helpers import CLI, write_scenario
from test_runtime import check_equals_sim, goals_failed, zflock_run

from zflock.config import load_scenario
from zflock.recording import open_recording


def test_realtime_flock_meets_goals_with_30_percent_of_states_dropped(tmp_path):
    path = write_scenario(tmp_path / "rt.toml", load_scenario("paper-free"), duration=20.0, mode="realtime")
    g, _run = zflock_run(path, tmp_path / "out", "--drop-states", "0.3")
    rx = sum(c.get("states_rx", 0) for n, c in g["health"].items() if n.startswith("robot"))
    dropped = sum(c.get("injected_drop", 0) for n, c in g["health"].items() if n.startswith("robot"))
    # Dropped states never reach the rx log (they are lost, as on a radio): rx counts the kept ones.
    assert rx > 0 and 0.25 < dropped / (rx + dropped) < 0.35, f"drop-states 0.3: {dropped} dropped, {rx} kept"
    assert not goals_failed(g), f"realtime paper-free 20 s, 30 % states dropped: {goals_failed(g)}"


# --------------------------------------------------------------------------- network namespaces + nftables


def _sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True, timeout=30)


@pytest.fixture
def lossy_namespaces(request):
    """Two namespaces joined by a veth pair: (router side, robot side, router address); packets leaving
    the robot side are dropped with the percentage given by the test's parameter."""
    if os.geteuid() != 0 or not shutil.which("ip") or not shutil.which("nft"):
        pytest.skip("needs root, iproute2 and nftables")
    loss = request.param
    tag = secrets.token_hex(3)
    ns_a, ns_b = f"zfa{tag}", f"zfb{tag}"
    try:
        _sh("ip", "netns", "add", ns_a)
        _sh("ip", "netns", "add", ns_b)
        _sh("ip", "link", "add", f"va{tag}", "netns", ns_a, "type", "veth", "peer", "name", f"vb{tag}", "netns", ns_b)
        for ns, dev, addr in ((ns_a, f"va{tag}", "10.231.7.1/24"), (ns_b, f"vb{tag}", "10.231.7.2/24")):
            _sh("ip", "-n", ns, "addr", "add", addr, "dev", dev)
            _sh("ip", "-n", ns, "link", "set", dev, "up")
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        _sh("ip", "netns", "exec", ns_b, "nft", "add", "table", "inet", "f")
        _sh("ip", "netns", "exec", ns_b, "nft", "add chain inet f out { type filter hook output priority 0 ; }")
        _sh("ip", "netns", "exec", ns_b, "nft", f'add rule inet f out oifname "vb{tag}" numgen random mod 100 < {loss} counter drop')
    except subprocess.CalledProcessError as exc:
        for ns in (ns_a, ns_b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        pytest.skip(f"network namespaces unavailable: {exc.stderr.decode(errors='replace')}")
    yield ns_a, ns_b, "10.231.7.1"
    for ns in (ns_a, ns_b):
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _distributed(tmp_path: Path, scenario: Path, ns_a: str, ns_b: str, addr: str, timeout_s: float) -> Path:
    """Router, recorder and world in ns_a; every robot in ns_b (behind the lossy link). Returns the MCAP."""
    scn = load_scenario(scenario)
    ep = f"tcp/{addr}:7447"
    mcap = tmp_path / "run.mcap"
    procs: list[subprocess.Popen] = []

    def start(ns: str, name: str, *argv: str) -> subprocess.Popen:
        p = subprocess.Popen(["ip", "netns", "exec", ns, *CLI, *argv], stdout=open(tmp_path / f"{name}.log", "wb"), stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        start(ns_a, "router", "router", "-l", ep)
        common = [str(scenario), "--run", "lossy", "-e", ep]
        rec = start(ns_a, "recorder", "record", *common, "--out", str(mcap))
        for i in range(scn.robots):
            start(ns_b, f"robot{i}", "agent", *common, "--id", str(i))
        world = start(ns_a, "world", "world", *common)
        assert world.wait(timeout=timeout_s) == 0, (tmp_path / "world.log").read_text()[-2000:]
        assert rec.wait(timeout=60) == 0, (tmp_path / "recorder.log").read_text()[-2000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 10
        for p in procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return mcap


def _dropped_packets(ns: str) -> int:
    out = subprocess.run(["ip", "netns", "exec", ns, "nft", "list", "chain", "inet", "f", "out"], capture_output=True, text=True, check=True).stdout
    return int(out.split("counter packets ")[1].split()[0])


@pytest.mark.slow
@pytest.mark.netns
@pytest.mark.parametrize("lossy_namespaces", [5], indirect=True)
def test_lockstep_stays_exact_over_a_lossy_link(tmp_path, lossy_namespaces):
    ns_a, ns_b, addr = lossy_namespaces
    path = write_scenario(tmp_path / "free.toml", load_scenario("paper-free"), duration=1.0)
    mcap = _distributed(tmp_path, path, ns_a, ns_b, addr, timeout_s=900)
    assert _dropped_packets(ns_b) > 0, "the nftables rule dropped nothing: the test did not test loss"
    check_equals_sim(load_scenario(path), [mcap.parent], "paper-free 1 s, 5 % packet loss")


@pytest.mark.slow
@pytest.mark.netns
@pytest.mark.parametrize("lossy_namespaces", [10], indirect=True)
def test_realtime_meets_goals_over_a_lossy_link(tmp_path, lossy_namespaces):
    from zflock.tools import analyze

    ns_a, ns_b, addr = lossy_namespaces
    path = write_scenario(tmp_path / "rt.toml", load_scenario("paper-free"), duration=30.0, mode="realtime")
    mcap = _distributed(tmp_path, path, ns_a, ns_b, addr, timeout_s=300)
    assert not open_recording(mcap).truncated
    assert _dropped_packets(ns_b) > 0, "the nftables rule dropped nothing: the test did not test loss"
    g = analyze.analyze(mcap).as_json()
    assert not goals_failed(g), f"realtime paper-free 30 s over 10 % packet loss: {goals_failed(g)}"
