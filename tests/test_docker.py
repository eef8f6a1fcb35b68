"""The Docker demo: the compose file validates offline and every service runs a valid zflock command.

No Docker engine runs here, so the image is not built; `docker-compose config -q` (Debian's
docker-compose, installed by .ci/run) validates the file, and each service's command is parsed
by zflock's own argument parser, so a renamed flag breaks this test rather than the demo.
"""

from __future__ import annotations

import argparse
import importlib
import shutil
import subprocess
from pathlib import Path

import pytest

from zflock import config
from zflock.tools.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"


def _services() -> dict[str, list[str]]:
    """service -> command, from `docker-compose config` (which resolves anchors and ${VAR:-default})."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    out = subprocess.run([exe, "-f", str(COMPOSE), "config"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"docker-compose config failed:\n{out.stderr}"
    import yaml  # docker-compose depends on PyYAML; only its Python needs it, so parse with its output format

    return {name: svc.get("command", []) for name, svc in yaml.safe_load(out.stdout)["services"].items()}


def test_compose_file_validates() -> None:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    out = subprocess.run([exe, "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"docker-compose config -q: rc={out.returncode}\n{out.stderr}"


def test_every_service_command_parses_and_every_robot_has_a_service() -> None:
    pytest.importorskip("yaml")
    services = _services()
    robots = set()
    for name, cmd in services.items():
        assert cmd and cmd[0] in COMMANDS, f"service {name}: command {cmd} is not a zflock subcommand"
        module = importlib.import_module(COMMANDS[cmd[0]][0])
        parser = argparse.ArgumentParser(prog=f"zflock {cmd[0]}", exit_on_error=False)
        module.add_arguments(parser)
        try:
            args = parser.parse_args(cmd[1:])
        except (argparse.ArgumentError, SystemExit) as exc:
            pytest.fail(f"service {name}: `zflock {' '.join(cmd)}` does not parse: {exc}")
        if cmd[0] == "agent":
            robots.add(args.id)
    scenario = next(c[1] for c in services.values() if c[0] == "world")
    n = config.load_scenario(scenario).robots
    assert robots == set(range(n)), f"scenario {scenario} has {n} robots; compose runs robots {sorted(robots)}"


def test_dockerfile_installs_the_project_and_runs_zflock() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert "pip install /opt/zflock" in text and 'ENTRYPOINT ["zflock"]' in text, text
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert "runs/" in ignored and ".git" in ignored, f".dockerignore: {ignored}"
