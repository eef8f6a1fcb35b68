"""Hosts on one machine for network faults: network namespaces on one bridge, and a host cut off.

Each ``Hosts.add`` makes a namespace with one veth into a bridge in a hub namespace (10.77.0.0/24,
an address only inside these namespaces); ``cut`` drops every packet of a host's link with
nftables (no netem on these machines, PLATFORM.md) and ``heal`` lifts it. Needs root, iproute2 and
nftables; ``available`` says why not. Used by the fault campaign (``zflock faults --processes``)
and the namespace tests.
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess

SUBNET = "10.77.0"  # only inside the namespaces made here
PORT = 7447


def _ip(*argv: str) -> None:
    subprocess.run(["ip", *argv], check=True, capture_output=True, timeout=30)


def available() -> str:
    """"" if namespaces and nftables can be used here, else why not."""
    if os.geteuid() != 0:
        return "needs root (network namespaces)"
    missing = [t for t in ("ip", "nft") if shutil.which(t) is None]
    return f"needs {' and '.join(missing)}" if missing else ""


class Hosts:
    """Namespaces on one bridge: ``add(name)`` gives a host its own namespace and address."""

    def __init__(self) -> None:
        self.tag = secrets.token_hex(2)
        self.hub = f"zfhub{self.tag}"
        self.ns: dict[str, str] = {}
        self.addr: dict[str, str] = {}
        self.dev: dict[str, str] = {}
        _ip("netns", "add", self.hub)
        _ip("-n", self.hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.hub, "link", "set", "br0", "up")

    def add(self, name: str) -> str:
        n = len(self.ns)
        ns = f"zf{self.tag}h{n}"
        _ip("netns", "add", ns)
        self.ns[name] = ns
        outer, inner = f"zb{self.tag}{n}", f"ze{self.tag}{n}"
        _ip("link", "add", outer, "netns", self.hub, "type", "veth", "peer", "name", inner, "netns", ns)
        _ip("-n", self.hub, "link", "set", outer, "master", "br0")
        _ip("-n", self.hub, "link", "set", outer, "up")
        self.addr[name] = f"{SUBNET}.{n + 1}"
        self.dev[name] = inner
        _ip("-n", ns, "addr", "add", f"{self.addr[name]}/24", "dev", inner)
        _ip("-n", ns, "link", "set", inner, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        return self.addr[name]

    def endpoint(self, name: str) -> str:
        return f"tcp/{self.addr[name]}:{PORT}"

    def exec_argv(self, name: str) -> list[str]:
        """The prefix that runs a command on host ``name``."""
        return ["ip", "netns", "exec", self.ns[name]]

    def cut(self, name: str) -> None:
        """Every packet in or out of host ``name``'s link dropped: the host is off the network."""
        ns, dev = self.ns[name], self.dev[name]
        for rule in ("add table inet cut", "add chain inet cut in { type filter hook input priority 0 ; }",
                     "add chain inet cut out { type filter hook output priority 0 ; }",
                     f'add rule inet cut in iifname "{dev}" counter drop', f'add rule inet cut out oifname "{dev}" counter drop'):
            subprocess.run(["ip", "netns", "exec", ns, "nft", rule], check=True, capture_output=True, timeout=30)

    def heal(self, name: str) -> None:
        subprocess.run(["ip", "netns", "exec", self.ns[name], "nft", "delete table inet cut"], check=True, capture_output=True, timeout=30)

    def remove(self) -> None:
        for ns in [*self.ns.values(), self.hub]:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30)
