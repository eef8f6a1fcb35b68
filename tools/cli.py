"""The ``zflock`` command: one subcommand per module, imported only when chosen.

Each subcommand module has ``add_arguments(parser)`` and ``run(args) -> int``; node programs
(world, agent, record, router) keep the shape of zenoh-python's examples inside that.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from zflock.errors import ZflockError

COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("zflock.tools.sim_cmd", "run a whole flock in one process (vectorised), record it, print the goals"),
    "run": ("zflock.tools.launcher", "start router, world, recorder and N robot processes; print the goals"),
    "analyze": ("zflock.tools.analyze", "goals, communication statistics and plots from a recording"),
    "scenarios": ("zflock.tools.scenarios_cmd", "list the built-in scenarios (or print one as TOML)"),
    "replay": ("zflock.tools.replay_cmd", "play a recording to Foxglove over WebSocket (live view)"),
    "compose": ("zflock.tools.compose_cmd", "write the Docker Compose demo (docker/compose.yaml; --secure: docker/compose.secure.yaml) for a scenario"),
    "secure": ("zflock.tools.secure_cmd", "make a secured deployment: CA, certificates, credentials, router access control"),
    "faults": ("zflock.tools.faults_cmd", "the fault campaign: fault and level -> every goal, plain and robust, on the paper's studies"),
    "attack": ("zflock.tools.attack_cmd", "replay the known attacks on real runs; print attack -> refused/detected/believed"),
    "world": ("zflock.world.node", "the world process: true state, clock, physics, obstacle agents"),
    "agent": ("zflock.agent.node", "one robot process"),
    "record": ("zflock.nodes.recorder", "record a run's whole key space to MCAP"),
    "router": ("zflock.nodes.router", "a Zenoh router (a Python session in router mode)"),
}


def emit(text: str) -> None:
    """Print a command's result (a goals table, JSON) on stdout, or on stderr if stdout is gone.

    Under ``zflock run | tee log`` a Ctrl-C reaches tee too: it exits, and the table printed after
    the run has stopped would be lost (and Python's failed flush at exit would change the exit
    status). Then the table goes to stderr, still the terminal, and stdout to /dev/null.
    """
    try:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        try:
            sys.stderr.write(text + "\n")
            sys.stderr.flush()
        except OSError:
            pass  # nowhere left to write to; the exit status still says how the run ended


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zflock", description="Bounded distributed flocking of nonholonomic robots over Zenoh.")
    p.add_argument("--version", action="version", version=f"zflock {__import__('zflock').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_mod, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        top = _top_parser()
        if not argv:
            top.print_help()
            return 2
        top.parse_args(argv)  # prints help/version, or errors on an unknown command
        return 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"zflock {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except ZflockError as exc:
        print(f"zflock {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
