"""The standard Zenoh flags -> zenoh.Config, ZENOH_CONFIG, multicast scouting off by default, and
that a configuration built from flags opens real sessions that talk (router + client on loopback)."""

from __future__ import annotations

import argparse
import json
import time

import pytest
import zenoh
from helpers import free_port, recv_within, zflock

from zflock.zenoh_cli import ZenohConfigError, add_zenoh_arguments, zenoh_config


def _config(argv: list[str], **defaults) -> zenoh.Config:
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, **defaults)
    return zenoh_config(p.parse_args(argv))


def _get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


@pytest.fixture(autouse=True)
def no_env_config(monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)


def test_defaults_are_client_to_router_without_multicast():
    conf = _config([], connect=["tcp/127.0.0.1:7447"])
    assert _get(conf, "mode") == "client"
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _get(conf, "scouting/multicast/enabled") is False, "multicast scouting must be off unless asked for"


def test_flags_override_defaults():
    argv = ["-m", "peer", "-e", "tcp/127.0.0.1:1", "-e", "tcp/127.0.0.1:2", "-l", "tcp/127.0.0.1:3"]
    conf = _config(argv, connect=["tcp/127.0.0.1:7447"])
    assert _get(conf, "mode") == "peer", argv
    assert _get(conf, "connect/endpoints") == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], argv
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:3"], argv


@pytest.mark.parametrize(
    "file_multicast, flags, expected",
    [
        (None, [], False),  # nobody asked: off
        (None, ["--multicast-scouting"], True),
        (True, [], True),  # the file asked for it explicitly
        (True, ["--no-multicast-scouting"], False),  # the standard flag wins over the file
        (False, ["--multicast-scouting"], True),
    ],
)
def test_multicast_scouting(tmp_path, file_multicast, flags, expected):
    body = {"mode": "peer"}
    if file_multicast is not None:
        body["scouting"] = {"multicast": {"enabled": file_multicast}}
    path = tmp_path / "z.json5"
    path.write_text(json.dumps(body))
    conf = _config(["-c", str(path), *flags])
    got = _get(conf, "scouting/multicast/enabled")
    assert got is expected, f"file multicast={file_multicast} flags={flags}: got {got}"
    assert _get(conf, "mode") == "client", "the flag default (client) overrides the file's mode"


def test_zenoh_config_env_is_the_base_and_c_wins(tmp_path, monkeypatch):
    env_file = tmp_path / "env.json5"
    env_file.write_text(json.dumps({"listen": {"endpoints": ["tcp/127.0.0.1:4001"]}, "queries_default_timeout": 1234}))
    monkeypatch.setenv("ZENOH_CONFIG", str(env_file))
    conf = _config([])
    assert _get(conf, "queries_default_timeout") == 1234, "ZENOH_CONFIG file not used as the base"
    assert _get(conf, "listen/endpoints") == ["tcp/127.0.0.1:4001"]
    assert _get(conf, "scouting/multicast/enabled") is False
    c_file = tmp_path / "c.json5"
    c_file.write_text(json.dumps({"queries_default_timeout": 99}))
    conf = _config(["-c", str(c_file)])
    assert _get(conf, "queries_default_timeout") == 99, "-c FILE must win over ZENOH_CONFIG"


def test_bad_config_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="bad.json5"):
        _config(["-c", str(bad)])
    with pytest.raises(ZenohConfigError, match="missing.json5"):
        _config(["-c", str(tmp_path / "missing.json5")])


def test_bad_mode_is_a_usage_error():
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    with pytest.raises(SystemExit) as e:
        p.parse_args(["-m", "router"])
    assert e.value.code == 2


def test_flag_built_configs_talk_through_a_router_session():
    """The router config of `zflock router` and the client config of the nodes, in real sessions."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_conf = _config(["-l", endpoint], mode="router", modes=("router",))
    client_conf = _config(["-e", endpoint])
    with zenoh.open(router_conf), zenoh.open(client_conf) as a, zenoh.open(client_conf) as b:
        sub = b.declare_subscriber("zflock-test/x", zenoh.handlers.FifoChannel(16))
        got = None
        deadline = time.monotonic() + 5
        while got is None and time.monotonic() < deadline:  # the subscription reaches the router asynchronously
            a.put("zflock-test/x", b"hello")
            got = recv_within(sub, 0.2)
        assert got is not None and got.payload.to_bytes() == b"hello", f"nothing through the router at {endpoint}"


def test_node_rejects_bad_run_id_with_exit_2():
    r = zflock("world", "paper-free", "--run", "a/b", timeout=60)
    assert r.returncode == 2, f"rc={r.returncode} stderr={r.stderr}"
    assert "run id" in r.stderr, r.stderr


# --------------------------------------------------------------------------- --secure DIR over -c BASE


def _secure_deployment(tmp_path):
    from zflock.tools.secure_cmd import init

    d = tmp_path / "creds"
    init(d, 2, [])
    base = tmp_path / "base.json5"
    # A base a node keeps under --secure: a query timeout, a lease, connect retries (finite here, so
    # a refused client fails instead of retrying for ever as the compose demo's does).
    base.write_text("// the node's own settings\n{ queries_default_timeout: 1234, transport: { link: { tx: { lease: 7000 } } },"
                    " connect: { timeout_ms: 2500, exit_on_failure: true } }\n")
    return d, base


def test_secure_lays_the_credentials_over_the_base_config(tmp_path):
    """-c BASE --secure DIR keeps BASE's settings and adds the node's TLS, user/password, the
    router's access control, tls/ endpoints. Kills: --secure replacing -c (base settings lost),
    another node's credentials, access control or tls/ conversion dropped, files not in DIR."""
    d, base = _secure_deployment(tmp_path)
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, connect=["tcp/127.0.0.1:7447"])
    conf = zenoh_config(p.parse_args(["-c", str(base), "--secure", str(d), "-e", "tcp/127.0.0.1:1"]), "robot1")
    got = {k: _get(conf, k) for k in ("queries_default_timeout", "transport/link/tx/lease", "connect/timeout_ms", "connect/endpoints",
                                      "transport/auth/usrpwd/user", "transport/link/tls/root_ca_certificate", "mode")}
    want = {"queries_default_timeout": 1234, "transport/link/tx/lease": 7000, "connect/timeout_ms": 2500, "connect/endpoints": ["tls/127.0.0.1:1"],
            "transport/auth/usrpwd/user": "robot1", "transport/link/tls/root_ca_certificate": str(d.resolve() / "ca.pem"), "mode": "client"}
    assert got == want, f"-c {base.read_text()} --secure {d}"
    router = _config(["-c", str(base), "-l", "tcp/127.0.0.1:2", "--secure", str(d)], mode="router", modes=("router",))
    acl = _get(router, "access_control")
    assert acl["enabled"] and acl["default_permission"] == "deny" and {s["id"] for s in acl["subjects"]} >= {"robot0-subject", "world-subject"}, acl
    assert _get(router, "listen/endpoints") == ["tls/127.0.0.1:2"] and _get(router, "queries_default_timeout") == 1234
    assert _get(router, "transport/auth/usrpwd/dictionary_file") == str(d.resolve() / "users.txt")
    assert _get(router, "transport/link/tls/listen_certificate") == str(d.resolve() / "router.pem")
    # Moved (as into a container's /secure): the files the credentials name are found in the new place.
    moved = d.rename(tmp_path / "elsewhere")
    conf = zenoh_config(p.parse_args(["-c", str(base), "--secure", str(moved)]), "robot0")
    assert _get(conf, "transport/link/tls/root_ca_certificate") == str(moved / "ca.pem"), "a moved deployment's CA not found in it"
    with pytest.raises(ZenohConfigError, match="robot7"):
        zenoh_config(p.parse_args(["--secure", str(moved)]), "robot7")


def test_a_secured_router_lets_in_a_credential_over_a_base_and_refuses_none(tmp_path):
    """Real sessions on loopback: robot 0 (-c BASE --secure DIR) puts its command through the
    secured router to the world, but not robot 1's; a client with the CA but no credential
    cannot connect. Kills: an overlay that loses the password or the CA (no session), the
    router's access control (robot 1's command arrives) or its authentication (the stranger in)."""
    d, base = _secure_deployment(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_conf = _config(["-l", endpoint, "--secure", str(d)], mode="router", modes=("router",))
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    client = lambda user: zenoh_config(p.parse_args(["-c", str(base), "-e", endpoint, "--secure", str(d)]), user)  # noqa: E731
    stranger = zenoh_config(p.parse_args(["-c", str(base), "-e", "tls/" + endpoint.removeprefix("tcp/")]))
    stranger.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(d / "ca.pem")))
    with zenoh.open(router_conf), zenoh.open(client("robot0")) as robot, zenoh.open(client("world")) as world:
        sub = world.declare_subscriber("zflock/r/robot/*/cmd", zenoh.handlers.FifoChannel(64))
        seen: list[str] = []
        deadline = time.monotonic() + 5
        while "zflock/r/robot/0/cmd" not in seen and time.monotonic() < deadline:  # the subscription reaches the router asynchronously
            robot.put("zflock/r/robot/1/cmd", b"u")  # before its own on the same link: had it passed, it would be in first
            robot.put("zflock/r/robot/0/cmd", b"u")
            if (s := recv_within(sub, 0.2)) is not None:
                seen.append(str(s.key_expr))
        while (s := sub.try_recv()) is not None:
            seen.append(str(s.key_expr))
        assert "zflock/r/robot/0/cmd" in seen, f"robot0's command did not reach the world through the secured router at {endpoint}"
        assert "zflock/r/robot/1/cmd" not in seen, f"robot0 put on robot 1's command key through the secured router: {seen}"
        t0 = time.monotonic()
        with pytest.raises(zenoh.ZError):
            zenoh.open(stranger).close()
        assert time.monotonic() - t0 < 10, "a refused client must fail within its base's connect timeout"
