"""``zflock router`` warns loudly when it listens beyond loopback without ``--secure``, and not with it.

The router listens on 0.0.0.0 inside a network namespace of its own (``unshare -n``: only a
loopback there), so nothing beyond this machine's loopback is ever reachable.
"""

from __future__ import annotations

import shutil
import signal
import subprocess

import pytest
from helpers import CLI, until, zflock

WARNING = "LISTENING BEYOND LOOPBACK"


def _router_log(tmp_path, *extra: str) -> str:
    log = tmp_path / f"router{len(extra)}.log"
    argv = " ".join([*CLI, "router", "-l", "tcp/0.0.0.0:7447", *extra])
    with log.open("w") as out:
        p = subprocess.Popen(["unshare", "-n", "sh", "-c", f"ip link set lo up && exec {argv}"], stdout=out, stderr=subprocess.STDOUT)
    try:
        until(lambda: "listening on" in log.read_text() or p.poll() is not None, 60, f"the router's start ({argv})")
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=30)
    return log.read_text()


@pytest.mark.skipif(shutil.which("unshare") is None or shutil.which("ip") is None, reason="needs unshare and ip (util-linux, iproute2)")
def test_router_warns_beyond_loopback_only_when_not_secured(tmp_path):
    """Mutants killed: the warning dropped, the warning shown for a secured router too."""
    plain = _router_log(tmp_path)
    if "Operation not permitted" in plain or "unshare failed" in plain:
        pytest.skip(f"cannot make a network namespace here: {plain[-300:]}")
    assert "listening on" in plain and WARNING in plain, plain[-2000:]
    secure = tmp_path / "secure"
    made = zflock("secure", "init", str(secure), "--robots", "1")
    assert made.returncode == 0, made.stderr
    secured = _router_log(tmp_path, "--secure", str(secure))
    assert "listening on" in secured and "tls/0.0.0.0:7447" in secured, secured[-2000:]
    assert WARNING not in secured, secured[-2000:]
