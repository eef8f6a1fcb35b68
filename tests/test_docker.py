"""The Docker demo: the compose files (plain and secured) validate offline, every service runs a
valid zflock command, and (slow) the image builds once and both demos run to their end under podman.

`docker-compose config -q` (Debian's docker-compose, installed by .ci/run) validates the file,
and each service's command is parsed by zflock's own argument parser, so a renamed flag breaks
this test rather than the demo. No Docker engine runs on the development machines; the slow test
uses Debian's podman behind its Docker API on a private socket, with a base image made from
Debian packages by mmdebstrap (no image registry needed), as ../shared/PLATFORM.md describes.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
from helpers import CLI, until

from zflock import config
from zflock.tools.cli import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker" / "compose.yaml"
COMPOSE_SECURE = ROOT / "docker" / "compose.secure.yaml"  # the secured demo (zflock compose --secure)
BOTH = pytest.mark.parametrize("compose", [COMPOSE, COMPOSE_SECURE], ids=["plain", "secure"])


def _services(compose: Path) -> dict[str, list[str]]:
    """service -> command, from `docker-compose config` (which resolves anchors and ${VAR:-default})."""
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    out = subprocess.run([exe, "-f", str(compose), "config"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"docker-compose config failed:\n{out.stderr}"
    import yaml  # docker-compose depends on PyYAML; only its Python needs it, so parse with its output format

    return {name: svc.get("command", []) for name, svc in yaml.safe_load(out.stdout)["services"].items()}


@BOTH
def test_compose_file_validates(compose: Path) -> None:
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose not installed (apt-get install docker-compose)")
    out = subprocess.run([exe, "-f", str(compose), "config", "-q"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"docker-compose config -q {compose}: rc={out.returncode}\n{out.stderr}"


@BOTH
def test_every_service_command_parses_and_every_robot_has_a_service(compose: Path) -> None:
    pytest.importorskip("yaml")
    services = _services(compose)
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
    for must in ("runs/", ".git", "**/.venv", "**/venv", "**/node_modules", "docker/secure", "**/*.key"):
        assert must in ignored, f".dockerignore lacks {must}: {ignored}"


# --------------------------------------------------------------------------- the demo, run (slow)

ULIMITS = ["--ulimit", "nofile=20000:20000", "--ulimit", "nproc=4096:4096"]  # podman here refuses to copy the host's
CA = "/etc/ssl/certs/ca-certificates.crt"  # pip inside the build verifies PyPI with the host's bundle


def _tools_or_skip() -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root: podman's system service and mmdebstrap run as root here")
    missing = [t for t in ("podman", "mmdebstrap", "docker-compose") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (apt-get install -y podman mmdebstrap docker-compose)")


def _sh(argv: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)


@pytest.fixture(scope="module")
def image(tmp_path_factory):
    """The project's image, built once per module by podman from a base made by mmdebstrap: its tag."""
    _tools_or_skip()
    tag = f"zflock-test-{os.getpid()}"
    base = tmp_path_factory.mktemp("image") / "base.tar"
    r = _sh(["mmdebstrap", "--variant=minbase", "--include=python3,python3-venv,python3-pip,ca-certificates,passwd", "bookworm", str(base)], 600)
    if r.returncode != 0:
        pytest.skip(f"mmdebstrap could not make a Debian base (no mirror?): {r.stderr[-800:]}")
    try:
        r = _sh(["podman", "import", "--change", "ENV PIP_BREAK_SYSTEM_PACKAGES=1", str(base), f"{tag}-base"], 300)
        assert r.returncode == 0, r.stderr
        r = _sh(["podman", "build", "--build-arg", f"BASE=localhost/{tag}-base", "-f", "docker/Dockerfile", "-t", f"{tag}:latest",
                 "-v", f"{CA}:{CA}:ro", *ULIMITS, "."], 900, cwd=ROOT)
        assert r.returncode == 0, f"podman build: {r.stdout[-2000:]}\n{r.stderr[-2000:]}"
        yield tag
    finally:
        for name in (f"{tag}:latest", f"{tag}-base"):
            _sh(["podman", "rmi", "-f", name], 120)


@contextlib.contextmanager
def _docker_api(tmp_path: Path):
    """podman's Docker API on a private socket, for docker-compose: DOCKER_HOST's value."""
    sock = tmp_path / "podman.sock"
    service = subprocess.Popen(["podman", "system", "service", "--time=0", f"unix://{sock}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        until(sock.exists, 30, "podman's API socket")
        yield f"unix://{sock}"
    finally:
        service.terminate()
        service.wait(30)


def _demo(image: str, tmp_path: Path, compose_file: Path, project: str) -> tuple[subprocess.CompletedProcess, dict[str, int], Path]:
    """`docker-compose up --abort-on-container-exit --exit-code-from world` of ``compose_file``: the
    result, every started container's exit code (service -> code) and the recording."""
    runs = tmp_path / "runs"
    runs.mkdir()
    os.chown(runs, 1000, 1000)  # "the user": the compose file's default 1000:1000
    with _docker_api(tmp_path) as host:
        env = {**os.environ, "DOCKER_HOST": host, "ZFLOCK_RUNS": str(runs), "ZFLOCK_RUN": "t1", "ZFLOCK_IMAGE": f"{image}:latest"}
        compose = ["docker-compose", "-f", str(compose_file), "-p", project]
        up = _sh([*compose, "up", "--abort-on-container-exit", "--exit-code-from", "world"], 600, env=env)
        ps = _sh(["podman", "ps", "-a", "--filter", f"label=com.docker.compose.project={project}", "--format",
                  '{{index .Labels "com.docker.compose.service"}} {{.ExitCode}}'], 60)
        _sh([*compose, "down"], 120, env=env)
    codes = {line.split()[0]: int(line.split()[1]) for line in ps.stdout.splitlines() if len(line.split()) == 2}
    return up, codes, runs / "t1.mcap"


def _same_goals_as_sim(mcap: Path, scenario: Path) -> None:
    got = json.loads(_sh([*CLI, "analyze", str(mcap), "--json"], 300).stdout)
    want = json.loads(_sh([*CLI, "sim", str(scenario), "--json", "--no-record"], 300).stdout)
    same = [k for k in ("t_heading_s", "t_speed_s", "d_min", "connected", "max_abs_u", "max_abs_tau", "robots", "ticks")]
    assert {k: got[k] for k in same} == {k: want[k] for k in same}, f"compose demo {got} != zflock sim {want}"
    assert got["recording"]["status"]["state"] == "done", got["recording"]["status"]


def _exits(up: subprocess.CompletedProcess) -> str:
    lines = [x for x in up.stdout.splitlines() if "exited with code" in x or "Aborting" in x or "WARNING" in x or "ERROR" in x]
    return f"compose up: rc {up.returncode}\n" + "\n".join(lines[-30:]) + f"\n{up.stderr[-2000:]}"


@pytest.mark.slow
def test_the_demo_builds_and_runs_to_its_end_under_podman(image, tmp_path):
    """mmdebstrap base -> the project's image -> `docker-compose up --abort-on-container-exit
    --exit-code-from world` through podman: returns 0 by itself, the recording is owned by the
    user the demo ran as, and it analyses to the same goals as `zflock sim` of the scenario."""
    scn = config.load_scenario("paper-free", duration=10.0)
    (tmp_path / "short.toml").write_text(config.to_toml(scn))
    r = _sh([*CLI, "compose", str(tmp_path / "short.toml"), "-o", str(tmp_path / "demo" / "compose.yaml")], 60)
    assert r.returncode == 0, r.stderr
    up, _codes, mcap = _demo(image, tmp_path, tmp_path / "demo" / "compose.yaml", image)
    assert up.returncode == 0, _exits(up)
    assert mcap.stat().st_uid == 1000, f"{mcap} owned by uid {mcap.stat().st_uid}, not the user it ran as (1000)"
    _same_goals_as_sim(mcap, tmp_path / "short.toml")


@pytest.mark.slow
def test_the_secured_demo_runs_to_its_end_under_podman(image, tmp_path):
    """`zflock compose --secure DIR` under podman: every service with only its own credential, TLS
    to `router`, the router's access control on; the run says done, every container exits 0 and
    the recording has `zflock sim`'s goals. Kills: a certificate not valid for `router`, a mount
    missing a file the JSON5 names, access rules that refuse what a node must do (the run stalls)."""
    from zflock.tools.secure_cmd import init

    scn = config.load_scenario("random", robots=3, duration=5.0)  # few robots, 500 ticks: the image build is the cost
    (tmp_path / "short.toml").write_text(config.to_toml(scn))
    secure = tmp_path / "demo" / "secure"
    init(secure, scn.robots, ["router"])
    for p in (secure, *secure.iterdir()):
        os.chown(p, 1000, 1000)  # `secure init` run as the user the containers run as (0600 files)
    r = _sh([*CLI, "compose", str(tmp_path / "short.toml"), "--secure", str(secure), "-o", str(tmp_path / "demo" / "compose.yaml")], 60)
    assert r.returncode == 0, r.stderr
    up, codes, mcap = _demo(image, tmp_path, tmp_path / "demo" / "compose.yaml", f"{image}-secure")
    assert up.returncode == 0, _exits(up)
    want = {"router", "recorder", "world", *(f"robot{i}" for i in range(scn.robots))}
    assert set(codes) == want and set(codes.values()) == {0}, f"exit codes {codes}\n{_exits(up)}"
    assert "listening on ['tls/0.0.0.0:7447']" in up.stdout and "done: " in up.stdout, up.stdout[-3000:]
    _same_goals_as_sim(mcap, tmp_path / "short.toml")
