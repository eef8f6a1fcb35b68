"""``zflock compose``: the committed docker/compose.yaml (and, with --secure, docker/compose.secure.yaml)
is its output, and what it generates is a valid demo; a secured one gives each service only its own credential.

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


# --------------------------------------------------------------------------- the secured demo (--secure DIR)

COMMITTED_SECURE = ROOT / "docker" / "compose.secure.yaml"
OWN_FILES = {"router": {"router.json5", "router.pem", "router.key", "users.txt"}}  # everyone else: <node>.json5 and the CA


def _secure_demo(tmp_path: Path, robots: int = 15) -> Path:
    """tmp/docker/secure made by `zflock secure init ... --host router`, as the committed file's header says."""
    from zflock.tools.secure_cmd import init

    init(tmp_path / "docker" / "secure", robots, ["router"])
    return tmp_path / "docker" / "secure"


def test_the_committed_secure_compose_file_is_zflock_compose_output(tmp_path):
    _secure_demo(tmp_path)
    r = zflock("compose", "--secure", "docker/secure", "-o", "docker/compose.secure.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "docker" / "compose.secure.yaml").read_text() == COMMITTED_SECURE.read_text(), (
        "docker/compose.secure.yaml differs from `zflock compose --secure docker/secure -o docker/compose.secure.yaml`: regenerate it")


def test_each_secured_service_mounts_only_its_own_credential_and_speaks_tls(tmp_path):
    """Kills: a service mounting DIR whole or another's credential, a tcp/ endpoint left, a
    recorder-only runs/ mount leaking to robots, a mount whose JSON5 names a file not mounted."""
    secure = _secure_demo(tmp_path)
    services = _config(COMMITTED_SECURE)["services"]
    assert set(services) == {"router", "recorder", "world", "analyze", *(f"robot{i}" for i in range(15))}, sorted(services)
    for name, svc in services.items():
        cmd, volumes = svc["command"], svc.get("volumes", [])
        mounts = {v.split(":")[1]: v.split(":")[0] for v in volumes}
        creds = {Path(t).name for t in mounts if t.startswith("/secure/")}
        if name == "analyze":
            assert creds == set() and "--secure" not in cmd, f"{name}: {volumes} {cmd}"
            continue
        want = OWN_FILES.get(name, {f"{name}.json5", "ca.pem"})
        assert creds == want, f"{name} mounts {sorted(creds)} of the credentials, not only its own {sorted(want)}: {volumes}"
        assert all(v.endswith(":ro") for v in volumes if ":/secure/" in v), f"{name}: credentials must be read-only: {volumes}"
        sources = {Path(src) for t, src in mounts.items() if t.startswith("/secure/")}
        assert sources == {ROOT / "docker" / "secure" / f for f in want}, f"{name}: mounted from {sorted(map(str, sources))}"
        assert ("/runs" in mounts) == (name == "recorder"), f"{name}: only the recorder (and analyze) mounts the recordings: {volumes}"
        assert cmd[cmd.index("--secure") + 1] == "/secure", f"{name}: {cmd}"
        endpoint = cmd[cmd.index("-l" if name == "router" else "-e") + 1]
        assert endpoint == ("tls/0.0.0.0:7447" if name == "router" else "tls/router:7447"), f"{name}: {cmd}"
        assert name == "router" or cmd[cmd.index("-c") + 1] == "/opt/zflock/docker/zenoh-client.json5", f"{name}: keeps the demo's client config: {cmd}"
    # Inside a container: only the mounted files, at /secure; the host's DIR is gone.
    for name in ("router", "world", "robot14"):
        box = tmp_path / "container" / name
        box.mkdir(parents=True)
        for f in (OWN_FILES.get(name) or {f"{name}.json5", "ca.pem"}):
            shutil.copy(secure / f, box / f)
    secure.rename(tmp_path / "gone")
    _sessions_from_containers(tmp_path / "container")


def _sessions_from_containers(boxes: Path) -> None:
    """The router and two clients, each configured from only its container's /secure, in real sessions."""
    import argparse
    import json

    import zenoh
    from helpers import free_port

    from zflock.zenoh_cli import add_zenoh_arguments, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"  # secure init's certificate is valid for loopback and `router`
    rp = argparse.ArgumentParser()
    add_zenoh_arguments(rp, mode="router", modes=("router",))
    router = zenoh_config(rp.parse_args(["-l", endpoint, "--secure", str(boxes / "router")]))
    cp = argparse.ArgumentParser()
    add_zenoh_arguments(cp)

    def client(name: str):
        conf = zenoh_config(cp.parse_args(["-e", endpoint, "-c", str(ROOT / "docker" / "zenoh-client.json5"), "--secure", str(boxes / name)]), name)
        tls = json.loads(conf.get_json("transport/link/tls/root_ca_certificate"))
        assert Path(tls).parent == boxes / name and Path(tls).is_file(), f"{name}: its CA {tls} is not in its container's /secure"
        conf.insert_json5("connect/timeout_ms", "5000")  # the demo retries for ever; a test must not
        conf.insert_json5("connect/exit_on_failure", "true")
        return conf

    with zenoh.open(router), zenoh.open(client("world")), zenoh.open(client("robot14")):
        pass  # both authenticated over TLS to the router


def test_secure_bad_arguments_are_refused_with_a_reason(tmp_path):
    from zflock.tools.secure_cmd import init

    init(tmp_path / "three", 3, ["router"])
    init(tmp_path / "loopback", 15, [])
    (tmp_path / "runs").mkdir()
    init(tmp_path / "runs" / "secure", 15, ["router"])
    cases = [
        (["--secure", "missing", "-o", "d/x.yaml"], "no such folder"),
        (["--secure", "three", "-o", "d/x.yaml"], "no credentials for robot3"),
        (["--secure", "loopback", "-o", "d/x.yaml"], "not valid for the host name `router`"),
        (["--secure", "runs/secure", "-o", "d/x.yaml"], "recordings folder"),
        (["--secure"], "expected one argument"),
    ]
    for argv, message in cases:
        r = zflock("compose", *argv, cwd=tmp_path)
        assert r.returncode == 2 and message in r.stderr, f"zflock compose {argv}: rc={r.returncode} stderr={r.stderr}"
        assert not (tmp_path / "d" / "x.yaml").exists(), argv
    r = zflock("compose", "random", "--robots", "3", "--secure", "three", "-o", "d/x.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
