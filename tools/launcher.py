"""``zflock run [SCENARIO]``: a whole distributed run — router, recorder, world and N robot processes.

Every node is its own OS process (``python -m zflock.tools.cli <node> ...``) in its own process
group, with its log in ``<run folder>/logs/``; the run folder (fresh, under ``--out``, default
``runs/``) also holds the effective ``scenario.toml``, ``run.mcap`` and the world's checkpoint;
a world, recorder or router that dies is started again (``tools.supervise``). The world reads the
scenario file; robots and recorder get the scenario from the world over Zenoh (``zflock.nodes.spec``). Progress is shown in
simulated seconds from the world's status. At the end — or on Ctrl-C/SIGTERM — the world is
stopped first (it tells the robots and the recorder), then every process group gets SIGTERM and,
after a bound, SIGKILL; children also die with the launcher (PR_SET_PDEATHSIG). Then the goals
are printed from the recording by ``zflock.tools.analyze`` (``--json``: as ``zflock analyze --json``).

``--connect ENDPOINT`` uses a router that is already running (e.g. ``zflock router -l
tcp/0.0.0.0:7447`` on a machine the robots can reach) instead of starting one; with
``--local-robots K`` only robots 0..K-1 start here and the world waits for the others, which
other machines start with the printed ``zflock agent --id I --run RUN -e ENDPOINT`` command
(no scenario file needed there).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import zenoh

from zflock import keys, protocol
from zflock.config import Scenario, load_scenario, to_toml, with_faults
from zflock.errors import LaunchError, ScenarioError
from zflock.layouts import initial_state
from zflock.nodes.runner import Stopped, StopSignals, probability
from zflock.recording.parts import part_file
from zflock.tools.cli import emit
from zflock.tools.fits import BASE_RSS_MB, ROBOT_RSS_MB, check_memory, mem_available_mb  # noqa: F401 - re-exported
from zflock.tools.supervise import Supervisor
from zflock.world.goals import check_precondition, start_refusal
from zflock.zenoh_cli import add_zenoh_arguments, open_session, zenoh_config

# Above this the start check (all pairs within R) could take longer than the spawning it precedes.
PRECONDITION_MAX_ROBOTS = 1000
ROUTER_UP_S = 15.0  # the router must accept connections within this
STOP_WORLD_S = 10.0  # the world announces the end and waits for the robots (bounded by its own linger)
FINISH_S = 30.0  # the recorder drains and finishes the MCAP
TERM_S = 5.0  # SIGTERM -> SIGKILL



def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default="paper-free", help="built-in name or TOML path (default paper-free)")
    p.add_argument("--robots", type=int, metavar="N", help="number of robots (not for explicit layouts)")
    p.add_argument("--mode", choices=("lockstep", "realtime"), help="timing mode (default: the scenario's, lockstep)")
    p.add_argument("--seed", type=int, metavar="S", help="scenario seed")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
    p.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR", help="a fresh run folder is made under DIR (default runs/)")
    p.add_argument("--json", action="store_true", help="print the goals as `zflock analyze --json` does")
    p.add_argument("-v", "--verbose", action="store_true", help="one health line per robot (default: robots folded into one line)")
    p.add_argument("--live", nargs="?", type=int, const=8765, metavar="PORT",
                   help="serve the run to Foxglove over WebSocket on 127.0.0.1:PORT (default 8765; needs foxglove-sdk)")
    p.add_argument("--connect", metavar="ENDPOINT", help="join this running router instead of starting one")
    p.add_argument("--local-robots", type=int, metavar="K", help="start only robots 0..K-1 here (others join via --connect)")
    p.add_argument(
        "--drop-states", type=probability, default=0.0, metavar="P",
        help="fault injection: every robot drops each received state message with probability P (seeded; = --fault loss=P)",
    )
    p.add_argument(
        "--fault", action="append", default=[], metavar="KEY=VALUE",
        help="a radio fault on the states robots receive, a key of the scenario's [faults] table (repeatable): "
             "loss=0.3, burst_p_good_bad=0.05, delay_ticks=2, delay_ms=50, jitter_ms=20, reorder=0.1, duplicate=0.05, senders=[0]",
    )
    p.add_argument("--force", action="store_true",
                   help="start even if the robots do not fit in this machine's available memory, or the start has a pair "
                        "closer than r0 (outside the theorem; refused otherwise)")
    p.add_argument(
        "--secure", type=Path, metavar="DIR",
        help="a secured run (`zflock secure init DIR --robots N`): TLS, a credential per node, the router's access control",
    )


def effective_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario with the command line's overrides, validated like a file."""
    scn = load_scenario(args.scenario, seed=args.seed, robots=args.robots, duration=args.duration, mode=args.mode)
    # In the scenario, so every robot (local or joining) has them and the recording says what was injected.
    return with_faults(scn, [*args.fault, *([f"loss={args.drop_states!r}"] if args.drop_states else [])])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl  # resolved here: the child must not dlopen


def _die_with_parent() -> None:
    # Runs in the child between fork and exec: PR_SET_PDEATHSIG = 1, a plain system call. The
    # launcher starts every child before it opens its Zenoh session (no other thread yet).
    _prctl(1, signal.SIGTERM)


# Robots run at this niceness on the shared machine: when their CPUs oversubscribe the cores the
# router (the radio), the world (the clock) and the recorder must still run, or a starved router
# leaves Zenoh links congested for the 5 s after which Zenoh closes them and the run falls apart.
# Raising one's own niceness needs no privilege; on real robots each has its own CPU.
ROBOT_NICE = 10


def _robot_preexec() -> None:
    _die_with_parent()
    os.nice(ROBOT_NICE)


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    argv: list[str] = field(default_factory=list)
    robot: bool = False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass


class Launch:
    """The processes of one run and how they end."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.logs = folder / "logs"
        self.logs.mkdir(parents=True)
        self.children: list[Child] = []

    def start(self, name: str, argv: list[str], *, robot: bool = False, log: Path | None = None) -> Child:
        """Start ``zflock ARGV`` as its own process group, output to logs/NAME.log; ``robot`` sets ROBOT_NICE."""
        log = log or self.logs / f"{name}.log"
        with open(log, "wb") as f:
            proc = subprocess.Popen(
                [sys.executable, "-m", "zflock.tools.cli", *argv],
                stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                start_new_session=True,  # own process group: the terminal's Ctrl-C reaches only us
                preexec_fn=_robot_preexec if robot else _die_with_parent,  # noqa: PLW1509 - see _die_with_parent
            )
        child = Child(name, proc, log, argv, robot)
        self.children.append(child)
        return child

    def restart(self, old: Child, extra: list[str]) -> Child:
        """``old`` (exited) started again with its argv and ``extra``, in its place; log NAME.2.log, .3 ..."""
        n = 2
        while (self.logs / f"{old.name}.{n}.log").exists():
            n += 1
        new = self.start(old.name, [*old.argv, *extra], robot=old.robot, log=self.logs / f"{old.name}.{n}.log")
        self.children.remove(new)
        self.children[self.children.index(old)] = new
        return new

    def wait(self, children: list[Child], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        for c in children:
            try:
                c.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop(self, children: list[Child]) -> None:
        """SIGTERM each process group, SIGKILL what is left after TERM_S; reaps them all."""
        for c in children:
            if c.alive():
                c.signal(signal.SIGTERM)
        if not self.wait(children, TERM_S):
            for c in children:
                if c.alive():
                    c.signal(signal.SIGKILL)
            self.wait(children, TERM_S)
        for c in children:
            c.signal(signal.SIGKILL)  # anything the child itself left in its group

    def tail(self, child: Child, lines: int = 5) -> str:
        try:
            return "\n".join(child.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def wait_for_recorder(launch: Launch, recorder: Child, mcap: Path) -> bool:
    """Wait for the recorder to finish: FINISH_S, and longer while the file still grows.

    Behind on an oversubscribed machine it may write its backlog well after the run has ended;
    stopping it then would lose what it holds. Gives up FINISH_S after the last growth.
    """
    def size() -> int:  # of every part: a restarted recorder writes the next one
        try:
            return sum(f.stat().st_size for f in mcap.parent.glob(f"{mcap.stem}*{mcap.suffix}"))
        except OSError:
            return -1

    last_size, last_growth = size(), time.monotonic()
    while not launch.wait([recorder], 1.0):
        now_size = size()
        if now_size != last_size:
            last_size, last_growth = now_size, time.monotonic()
        elif time.monotonic() - last_growth > FINISH_S:
            return False
    return True


def start_router(launch: Launch, stop: StopSignals | None = None, secure: list[str] | None = None) -> tuple[Child, str]:
    for _ in range(3):  # a free port can be taken between asking and binding: try another
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = launch.start("router", ["router", "-l", endpoint, *(secure or [])])
        port = int(endpoint.rsplit(":", 1)[1])
        deadline = time.monotonic() + ROUTER_UP_S
        while router.alive() and time.monotonic() < deadline:
            if stop is not None and stop.requested:
                raise Stopped(stop.signum)
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                return router, endpoint
            except OSError:
                time.sleep(0.05)  # bounded poll for the listener
        launch.stop([router])
        launch.children.remove(router)
    raise LaunchError(f"the router did not come up; see {router.log}:\n{launch.tail(router)}")


def start_robots(launch: Launch, stop: StopSignals, count: int, argv: list[str]) -> list[Child]:
    """Robots 0..count-1; thousands take a while, so Ctrl-C stops the spawning too."""
    robots: list[Child] = []
    for i in range(count):
        if stop.requested:
            raise Stopped(stop.signum)
        robots.append(launch.start(f"robot{i}", [*argv, "--id", str(i)], robot=True))
    return robots


def client_config(endpoint: str, secure: Path | None = None) -> zenoh.Config:
    """A client of ``endpoint`` with zflock's defaults (multicast off)."""
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p, connect=[endpoint])
    return zenoh_config(p.parse_args([] if secure is None else ["--secure", str(secure)]), "launcher")


@contextlib.contextmanager
def _live_view(port: int | None, session: zenoh.Session, scn: Scenario, run: str):
    """``--live``: the run served to Foxglove (``zflock.tools.live``) while it lasts."""
    if port is None:
        yield
        return
    from zflock.tools import live  # foxglove-sdk is only needed here

    server = live.Server(f"zflock {run}", port)
    bridge = live.Bridge(server, scn, run)
    bridge.attach(session)
    print(f"zflock run: live view on ws://127.0.0.1:{server.port} (Foxglove: Open connection -> Foxglove WebSocket)", file=sys.stderr)
    try:
        yield
    finally:
        bridge.close()
        server.close()


def preflight(args: argparse.Namespace, scn: Scenario) -> list[str]:
    """What must hold before anything starts (robot count, memory, credentials); the nodes' ``--secure`` flags."""
    if args.local_robots is not None and not 0 <= args.local_robots <= scn.robots:
        raise ScenarioError(f"--local-robots {args.local_robots}: must be in 0..{scn.robots}")
    check_memory(scn.robots if args.local_robots is None else args.local_robots, mem_available_mb(), args.force)
    if scn.robots <= PRECONDITION_MAX_ROBOTS:  # outside the theorem: say so, run anyway -- unless a pair is closer than r0
        pre = check_precondition(scn, initial_state(scn))
        refusal = start_refusal(pre)
        if refusal and not args.force:
            raise ScenarioError(refusal)
        for warning in pre.warnings:
            print(f"zflock run: warning: {warning}", file=sys.stderr)
    if args.secure is None:
        return []
    if not (args.secure / f"robot{scn.robots - 1}.json5").is_file():
        raise LaunchError(f"--secure {args.secure}: no credentials for robot {scn.robots - 1} (zflock secure init {args.secure} --robots {scn.robots})")
    return ["--secure", str(args.secure.resolve())]


def run(args: argparse.Namespace) -> int:
    scn = effective_scenario(args)
    secure = preflight(args, scn)
    run_id = keys.new_run_id(scn.name)
    folder = args.out / run_id
    try:
        launch = Launch(folder)
    except OSError as exc:
        raise LaunchError(f"cannot make the run folder {folder}: {exc}") from exc
    scenario_path = folder / "scenario.toml"
    scenario_path.write_text(to_toml(scn))
    mcap = folder / "run.mcap"
    stop = StopSignals()
    status: protocol.WorldStatus | None = None
    interrupted = False
    failure: str | None = None
    try:
        if args.connect:
            endpoint = args.connect
        else:
            _router, endpoint = start_router(launch, stop, secure)
        # Only the world reads the scenario file; robots and recorder ask the world for it over Zenoh.
        common = ["--run", run_id, "-e", endpoint, *secure]
        recorder = launch.start("recorder", ["record", *common, "--out", str(mcap)])
        local = scn.robots if args.local_robots is None else args.local_robots
        robots = start_robots(launch, stop, local, ["agent", *common])
        ckpt = folder / "world.ckpt"  # a restarted world resumes from it (tools.supervise)
        world = launch.start("world", ["world", str(scenario_path), *common, "--checkpoint", str(ckpt)])
        print(f"zflock run: {run_id}: {scn.name}, {scn.robots} robots, {scn.runtime.mode}, {scn.timing.duration:g} s -> {folder}", file=sys.stderr)
        if local < scn.robots:
            print(f"zflock run: waiting for robots {local}..{scn.robots - 1}: start each with\n"
                  f"  zflock agent --id I --run {run_id} -e {endpoint}", file=sys.stderr)
        with open_session(client_config(endpoint, args.secure)) as session, _live_view(args.live, session, scn, run_id):
            status = Supervisor(launch, scn, run_id, stop, ckpt.exists).watch(session, sys.stderr.isatty())
        world, recorder = (next(c for c in launch.children if c.name == name) for name in ("world", "recorder"))
        if world.proc.returncode != 0:
            failure = f"the world exited with {world.proc.returncode}; see {world.log}:\n{launch.tail(world)}"
        if not wait_for_recorder(launch, recorder, mcap):
            failure = failure or f"the recorder did not finish within {FINISH_S:g} s of its last write; see {recorder.log}"
        launch.wait(robots, TERM_S)
    except Stopped:
        interrupted = True
        print("zflock run: interrupted; stopping the run", file=sys.stderr)
        world = next((c for c in launch.children if c.name == "world"), None)
        if world is not None and world.alive():
            world.signal(signal.SIGTERM)  # the world tells robots and recorder: aborted
            launch.wait([world], STOP_WORLD_S)
        if world is not None and mcap.exists():  # without a world, or before its start, the recorder has nothing to finish
            launch.wait([c for c in launch.children if c.name == "recorder"], FINISH_S)
    except LaunchError as exc:
        failure = str(exc)
    finally:
        others = [c for c in launch.children if c.name != "router"]
        launch.stop(others)
        launch.stop([c for c in launch.children if c.name == "router"])  # last: the others talk through it
    if failure:
        print(f"zflock run: error: {failure}", file=sys.stderr)
    return report(folder if part_file(mcap, 2).exists() else mcap, args.json, status, interrupted, failure, args.verbose)


def report(mcap: Path, as_json: bool, status: protocol.WorldStatus | None, interrupted: bool, failure: str | None, verbose: bool = False) -> int:
    from zflock.tools import analyze  # the analysis is only needed once the run is over

    if not mcap.exists():
        print(f"zflock run: no recording at {mcap}", file=sys.stderr)
        return 130 if interrupted else 1
    try:
        a = analyze.analyze(mcap)
    except Exception as exc:  # noqa: BLE001 - a partial recording may not analyse; say so, keep the file
        print(f"zflock run: cannot analyse {mcap}: {exc}", file=sys.stderr)
        return 1
    emit(msgspec.json.encode(a.as_json()).decode() if as_json else analyze.report(a, verbose))  # kept under `| tee` and Ctrl-C
    print(f"zflock run: recording {mcap}", file=sys.stderr)
    if interrupted:
        return 130
    return 1 if failure or status is None or status.state != "done" else 0
