"""The live view: ``zflock run --live`` and ``zflock replay --live`` serve SceneUpdates that a real
Foxglove WebSocket client (npm @foxglove/ws-protocol asking for ``foxglove.sdk.v1``, the subprotocol
the Foxglove app uses with foxglove-sdk's server) receives and that validate against Foxglove's
official schema (tests/js/live_client.mjs)."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path

import pytest
from helpers import CLI, free_port, lasting, record_sim, stop_all
from test_foxglove import JS, node_with_packages

from zflock import keys, protocol
from zflock.config import load_scenario

pytest.importorskip("foxglove", reason="foxglove-sdk not installed (pip install foxglove-sdk)")
CLIENT = JS / "live_client.mjs"


@pytest.fixture(scope="module")
def node() -> str:
    return node_with_packages()


def client(exe: str, port: int, scenes: int, timeout_s: float) -> tuple[int, dict]:
    r = subprocess.run([exe, str(CLIENT), f"ws://127.0.0.1:{port}", str(scenes), str(timeout_s)], capture_output=True, text=True, timeout=timeout_s + 30)
    assert r.stdout, f"live_client.mjs: rc={r.returncode}, no report\n{r.stderr[-2000:]}"
    return r.returncode, json.loads(r.stdout)


def test_a_websocket_client_receives_scene_updates_from_a_running_flock(node, tmp_path):
    port = free_port()
    err = open(tmp_path / "launcher.err", "w")
    launcher = subprocess.Popen([*CLI, "run", "paper-free", "--robots", "4", "--mode", "realtime", "--duration", "12", "--live", str(port),
                                 "--out", str(tmp_path), "--json"], stdout=subprocess.PIPE, stderr=err)
    try:
        rc, report = client(node, port, scenes=20, timeout_s=40)
        assert rc == 0 and report["scenes"] >= 20 and report["robots_seen"] == 4, f"{report}\n{(tmp_path / 'launcher.err').read_text()[-2000:]}"
        leaves = {t.split("/", 2)[2]: s for t, s in report["channels"].items()}
        assert leaves["viz/scene"] == "foxglove.SceneUpdate" and leaves["robot/*/odom"] == "zflock.Odometry", leaves
        assert {"robot/*/cmd", "world/graph", "world/status"} <= set(leaves), leaves
        out, _ = launcher.communicate(timeout=120)
        assert launcher.returncode == 0, (tmp_path / "launcher.err").read_text()[-2000:]
        assert json.loads(out)["robots"] == 4
    finally:
        stop_all(launcher)


def test_replay_serves_a_recording_at_a_chosen_speed(node, tmp_path):
    path = tmp_path / "sim.mcap"
    record_sim(lasting(load_scenario("paper-obstacle"), 8.0), path, run="replayed")
    port = free_port()
    player = subprocess.Popen([*CLI, "replay", str(path), "--live", str(port), "--speed", "4", "--wait", "20"], stderr=subprocess.PIPE, text=True)
    try:
        rc, report = client(node, port, scenes=30, timeout_s=30)
        assert rc == 0 and report["robots_seen"] == 15, report
        assert report["messages"]["zflock/replayed/robot/*/odom"] >= 15 * 290, report["messages"]
        player.send_signal(signal.SIGINT)
        _, stderr = player.communicate(timeout=30)
        assert player.returncode in (0, 130), stderr
    finally:
        stop_all(player)


def test_the_bridge_forwards_valid_samples_and_counts_hostile_ones():
    from zflock.tools import live

    scn = load_scenario("paper-free")
    server = live.Server("test", 0)
    try:
        bridge = live.Bridge(server, scn, "r")
        odom = protocol.Odometry(run="r", tick=0, t_ns=0, id=0, x=1.0, y=2.0, theta=0.0, v=0.0, w=0.0)
        bridge.forward(keys.odom("r", 0), protocol.encode(odom))
        bridge.forward(keys.odom("r", 1), protocol.encode(odom))  # id 0 on robot 1's key
        bridge.forward(keys.odom("r", 0), b'{"type":"odom","x":NaN}')
        bridge.forward(keys.graph("r"), protocol.encode(protocol.Graph(run="r", tick=0, t_ns=0)))
        assert bridge.counters == {"forwarded": 2, "refused": 2, "scenes": 1, "errors": 0}, bridge.counters
        assert set(server.channels) == {"zflock/r/robot/*/odom", "zflock/r/world/graph", "zflock/r/viz/scene"}, server.channels
    finally:
        server.close()


def test_replay_refuses_a_missing_file(tmp_path: Path):
    r = subprocess.run([*CLI, "replay", str(tmp_path / "absent.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no recording" in r.stderr, r.stderr
