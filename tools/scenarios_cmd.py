"""``zflock scenarios [NAME]``: list the built-ins, or print one (a name or a path) as full TOML."""

from __future__ import annotations

import argparse

from zflock import config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", help="print this scenario (built-in name or path) with every default filled in")


def run(args: argparse.Namespace) -> int:
    if args.scenario:
        print(config.to_toml(config.load_scenario(args.scenario)), end="")
        return 0
    for name in config.builtin_names():
        scn = config.load_scenario(name)
        print(f"{name:<16} {scn.robots:>4} robots {scn.timing.duration:>6g} s  {scn.description}")
    return 0
