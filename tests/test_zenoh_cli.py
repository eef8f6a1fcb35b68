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
