"""Issue 9's attacks replayed by an outsider's plain Zenoh client against real plain runs (loopback).

Each attack gets a fresh lockstep ``zflock run --connect ROUTER`` (real router, world, recorder
and robot processes) and ``zflock.tools.attack_cmd``'s outsider, bounded in messages and time.
Properties: no run hangs (the launcher exits 0 within its timeout), the goals hold (a robot the
attack takes out is braked by the world and left out of the flock's goals while braked), the attack's
messages are counted as refused or detected in the recorded health (never believed), and where
the attack was wholly refused the lockstep run still equals ``zflock sim`` within 1e-9.

The whole suite is slow (``pytest -m slow tests/test_attacks.py``, ~6 min on 2 cores); the
default suite runs the ghost-token case on a short run (the robot timeout in real processes).
SECURITY.md keeps the table ``python -m zflock.tools.attack_cmd`` prints.
"""

from __future__ import annotations

import subprocess
import sys
import time

import msgspec
import pytest

from zflock.config import load_scenario, to_toml
from zflock.tools import attack_cmd
from zflock.tools.launcher import free_port

# Wholly refused: the run is the one it would have been. Contained only (two senders' commands
# not applied, a robot killed: braked): the goals hold, the trajectory differs.
EXACT = {"forged-state", "absurd-values", "fake-status", "large-payloads", "flood"}


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = open(tmp_path_factory.mktemp("router") / "router.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "zflock.tools.cli", "router", "-l", endpoint], stdout=log, stderr=subprocess.STDOUT)
    time.sleep(0.5)  # the listener; every run's clients retry their connect anyway
    yield endpoint, set()
    proc.terminate()
    proc.wait(10)


def _check(row: attack_cmd.Row, t_limit_s: float) -> None:
    label = f"{row.attack.name}: {row.markdown()}"
    assert row.rc == 0, f"{label}: the run did not end well"
    assert row.wall_s < t_limit_s, f"{label}: took {row.wall_s:.0f} s (a hang?)"
    assert row.outcome != "believed", f"{label}: nothing counted its messages"
    assert not row.goals_failed, f"{label}: goals {row.goals_failed}"
    if row.attack.robot_lost:  # the robot taken out is braked, and nobody else
        assert row.braked == (["14"] if row.attack.one_short else ["2"]), f"{label}: braked {row.braked}"
    assert row.sent > 0, label
    if row.attack.name in EXACT:
        assert row.sim_error is not None and row.sim_error <= 1e-9, f"{label}: a refused attack changed the run"


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("attack", attack_cmd.ATTACKS, ids=[a.name for a in attack_cmd.ATTACKS])
def test_attack_is_refused_or_detected_and_the_goals_hold(attack, router, tmp_path):
    endpoint, known = router
    row = attack_cmd.run_attack(attack, "paper-free", 20.0, tmp_path, endpoint, known)
    _check(row, 300)


def test_a_ghost_token_does_not_hang_a_lockstep_run(router, tmp_path):
    """The run starts one robot short; the outsider's token stands in for it and never commands:
    the world declares it dead after runtime.robot_timeout and the run goes on to done."""
    endpoint, known = router
    scn = load_scenario("paper-free")
    scn = msgspec.structs.replace(scn, runtime=msgspec.structs.replace(scn.runtime, robot_timeout=1.5))
    path = tmp_path / "short-timeout.toml"
    path.write_text(to_toml(scn))
    ghost = next(a for a in attack_cmd.ATTACKS if a.name == "ghost-token")
    t0 = time.monotonic()
    row = attack_cmd.run_attack(ghost, str(path), 3.0, tmp_path, endpoint, known)
    assert row.counted.get("robot_timeout") == 1, f"the ghost must time out exactly once: {row.markdown()}"
    # Its body is braked from tick 0 on (it never commands); mutant killed: no brake for a robot never seen.
    assert row.braked == ["14"], f"braked {row.braked}: {row.markdown()}"
    assert row.rc == 0 and time.monotonic() - t0 < 120, row.markdown()
    folder = next((tmp_path / "ghost-token").iterdir())
    world_log = (folder / "logs" / "world.log").read_text()
    assert "robots [14] sent no command within 1.5 s: declared dead" in world_log, world_log[-2000:]


# --------------------------------------------------------------------------- secured deployments


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """``zflock secure init`` for 15 robots and a router started with it: (DIR, tcp endpoint)."""
    from zflock.tools.secure_cmd import init

    d = tmp_path_factory.mktemp("secure") / "creds"
    init(d, 15, [])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = open(d.parent / "router.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "zflock.tools.cli", "router", "-l", endpoint, "--secure", str(d)], stdout=log, stderr=subprocess.STDOUT)
    time.sleep(0.5)  # the listener; clients retry their connect
    yield d, endpoint
    proc.terminate()
    proc.wait(10)


def test_without_credentials_no_session_and_with_robot_3s_none_on_robot_5s_keys(secured):
    import zenoh

    from zflock import keys

    d, endpoint = secured
    row = attack_cmd.no_credentials(endpoint, d)
    assert "refused (router)" in row and "cannot connect" in row, row
    run = "secured"
    with zenoh.open(attack_cmd._conf(endpoint, d, "recorder")) as eyes, zenoh.open(attack_cmd._conf(endpoint, d, "robot3")) as r3:
        seen = eyes.declare_subscriber(f"zflock/{run}/**", zenoh.handlers.FifoChannel(1000))
        time.sleep(0.3)  # the subscription reaches the router
        tries = {
            keys.cmd(run, 3): True, keys.state(run, (0, 0), 3): True, keys.health(run, "robot3"): True,  # its own keys
            keys.cmd(run, 5): False, keys.state(run, (0, 0), 5): False, keys.odom(run, 5): False, keys.odom(run, 3): False,
            keys.status(run): False, keys.graph(run): False, keys.health(run, "world"): False,
        }
        deadline = time.monotonic() + 10
        got: set[str] = set()
        while time.monotonic() < deadline and not {k for k, ok in tries.items() if ok} <= got:
            for k in tries:
                r3.put(k, b"from robot 3")
            time.sleep(0.05)  # bounded poll for what came through
            while (s := seen.try_recv()) is not None:
                got.add(str(s.key_expr))
    allowed = {k for k, ok in tries.items() if ok}
    assert got == allowed, f"robot 3's credentials put through {sorted(got)}; only {sorted(allowed)} may pass"


def test_a_secured_lockstep_run_equals_sim(secured, tmp_path):
    from zflock.config import load_scenario

    d, _endpoint = secured
    r = subprocess.run(
        [sys.executable, "-m", "zflock.tools.cli", "run", "paper-free", "--duration", "2", "--secure", str(d), "--out", str(tmp_path), "--json"],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    mcap = next(tmp_path.glob("*/run.mcap"))
    err = attack_cmd.sim_error(mcap, load_scenario("paper-free", duration=2.0))
    assert err <= 1e-9, f"a secured lockstep run differs from zflock sim by {err} m"
    router_log = next(tmp_path.glob("*/logs/router.log")).read_text()
    assert "tls/127.0.0.1" in router_log, router_log[-1000:]
