"""``zflock compose``: the committed docker/compose.yaml is its output, and what it generates is a valid demo.

The demo itself runs under podman in tests/test_docker.py (slow).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from helpers import zflock

from zflock.config import load_scenario

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "docker" / "compose.yaml"


def _config(path: Path) -> dict:
    """``docker-compose config`` of ``path``, parsed (anchors merged, ${VAR:-default} resolved)."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    yaml = pytest.importorskip("yaml")
    out = subprocess.run([exe, "-f", str(path), "config"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"docker-compose config {path}: rc={out.returncode}\n{out.stderr}"
    return yaml.safe_load(out.stdout)


def test_the_committed_compose_file_is_zflock_compose_output():
    r = zflock("compose")
    assert r.returncode == 0, r.stderr
    assert r.stdout == COMMITTED.read_text(), "docker/compose.yaml differs from `zflock compose`: run `zflock compose -o docker/compose.yaml`"


def test_the_demo_ends_with_the_run_and_records_for_the_user():
    doc = _config(COMMITTED)
    services = doc["services"]
    clients = {n: s for n, s in services.items() if n not in ("router", "analyze")}
    for name, svc in services.items():
        assert svc["user"] == "1000:1000" and svc["volumes"][0].endswith(":/runs:rw"), f"{name}: {svc.get('user')} {svc.get('volumes')}"
        assert "restart" not in svc, f"{name}: a restart would end `up --abort-on-container-exit` at start"
    for name, svc in clients.items():
        cmd = svc["command"]
        assert cmd[cmd.index("-c") + 1] == "/opt/zflock/docker/zenoh-client.json5", f"{name}: {cmd}"
    header = COMMITTED.read_text()
    assert "up --abort-on-container-exit --exit-code-from world" in header, "the documented command must end by itself"
    text = (ROOT / "docker" / "zenoh-client.json5").read_text()
    assert "timeout_ms: -1" in text and "exit_on_failure: false" in text, text


def test_a_scenario_file_with_fewer_robots_is_mounted_into_the_world(tmp_path):
    out = tmp_path / "demo" / "compose.yaml"
    r = zflock("compose", "random", "--robots", "3", "-o", str(out))
    assert r.returncode == 0, r.stderr
    scn = load_scenario(str(out.parent / "scenario.toml"))
    assert scn.robots == 3 and scn.name == "random", scn
    services = _config(out)["services"]
    robots = sorted(int(s["command"][s["command"].index("--id") + 1]) for n, s in services.items() if s["command"][0] == "agent")
    assert robots == [0, 1, 2], robots
    world = services["world"]
    assert world["command"][1] == "/opt/scenario.toml" and any(v.endswith(":/opt/scenario.toml:ro") for v in world["volumes"]), world


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--robots", "3"], "needs -o FILE"), (["no-such-scenario"], "no-such-scenario"), (["--robots", "0", "-o", "x.yaml"], "robots")],
)
def test_bad_arguments_are_refused_with_a_reason(tmp_path, argv, message):
    r = zflock("compose", *argv, cwd=tmp_path)
    assert r.returncode == 2 and message in r.stderr, f"zflock compose {argv}: rc={r.returncode} stderr={r.stderr}"
    assert not (tmp_path / "x.yaml").exists()
