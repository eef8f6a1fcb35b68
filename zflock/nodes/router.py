"""``zflock router``: a Zenoh router, i.e. a Python session opened in router mode with a listen endpoint.

No ``zenohd`` ships on PyPI; a router-mode session routes for every client and peer that
connects to it. Runs until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import json
import threading

import zenoh

from zflock.nodes import runner
from zflock.nodes.runner import Node
from zflock.zenoh_cli import DEFAULT_ROUTER, add_zenoh_arguments, beyond_loopback, open_session


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_zenoh_arguments(p, mode="router", listen=[DEFAULT_ROUTER], modes=("router",))


def main(conf: zenoh.Config, args: argparse.Namespace, node: Node) -> int:
    with open_session(conf) as session:
        listen = json.loads(conf.get_json("listen/endpoints"))
        node.log.info("router %s listening on %s", session.zid(), listen)
        secured = getattr(args, "secure", None) is not None  # TLS, passwords and access control: strangers are kept out
        for ep in [] if secured else beyond_loopback(listen if isinstance(listen, list) else []):
            node.log.warning(
                "LISTENING BEYOND LOOPBACK on %s with no authentication: anyone who reaches it can read and put on "
                "every run's keys (the plausibility checks hold, nothing else does; see SECURITY.md)", ep,
            )
        idle = threading.Event()
        while not node.stop.requested:
            idle.wait(0.2)  # nothing to do but route: wake only to notice a stop
    node.log.info("router stopped")
    return 0


def run(args: argparse.Namespace) -> int:
    return runner.run(args, "router", main)
