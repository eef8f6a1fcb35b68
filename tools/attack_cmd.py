"""``zflock attack``: replay issue 9's attacks on real runs and print what became of each.

For every attack a fresh plain run (``zflock run SCENARIO --connect ROUTER``, lockstep, loopback
only) is started behind a router this command starts; an outsider — a plain Zenoh client with
no credentials — finds the run id on ``zflock/*/world/status`` as anyone on the router could,
waits until the flock is under way and attacks, bounded in messages and seconds (``Outsider``).
What became of it is read from the run alone: the refusals counted in the recorded health of
world, robots and recorder (per reason), the goals (``zflock analyze``), whether the lockstep
trajectory still equals ``zflock sim`` (an attack that was wholly refused leaves no trace), the
launcher's exit status and its wall time (no run may hang). Outcome per attack: ``refused`` (its
messages counted as refused), ``detected`` (noticed and contained: two senders, a robot timed
out, an end not confirmed), ``believed`` (nothing counted).

``--secure DIR`` attacks secured runs instead (``zflock secure init DIR``): the attacker holds
robot 3's credentials (what a compromised robot could do) and watches with a leaked read-only
recorder credential; a session without credentials is tried first. What the router's access
control drops never reaches a node to be counted: such an attack is ``refused (router)`` when
the lockstep run still equals ``zflock sim``.

The tables of the last runs are in SECURITY.md. ``python -m zflock.tools.attack_cmd`` runs it too.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from zflock import keys
from zflock.config import Scenario, load_scenario
from zflock.tools.attacks import ATTACKS, START_TICK, Attack, Outsider
from zflock.tools.launcher import client_config, free_port
from zflock.world.sim import simulate
from zflock.zenoh_cli import open_session

CLI = [sys.executable, "-m", "zflock.tools.cli"]
DETECTED = ("two_senders", "robot_timeout", "unconfirmed", "contradicted")


@dataclass
class Row:
    attack: Attack
    sent: int
    counted: dict[str, int]
    goals_failed: list[str]
    sim_error: float | None  # max |position - zflock sim| [m] over the run; None where the run is not sim's
    rc: int
    wall_s: float
    secure: bool = False
    braked: list[str] = field(default_factory=list)  # robots the world braked (zflock analyze's braking)

    @property
    def outcome(self) -> str:
        if not self.counted:  # secured: the router's access control drops it, so nothing reaches a node to count
            # Lockstep: the run is exactly the unattacked one. Realtime has no reference run: the goals held.
            untouched = self.sim_error <= 1e-9 if self.sim_error is not None else self.attack.mode != "lockstep" and not self.goals_failed
            return "refused (router)" if self.secure and (untouched or self.attack.robot_lost) else "believed"
        return "detected" if any(r.endswith(d) for r in self.counted for d in DETECTED) else "refused"

    def markdown(self) -> str:
        counted = ", ".join(f"{k} {v}" for k, v in sorted(self.counted.items())) or "nothing"
        goals = "held" if not self.goals_failed else "FAILED: " + "; ".join(self.goals_failed)
        if self.attack.robot_lost:  # its body braked to rest: out of the flock's goals, still in d_min
            goals += f" (robot{'s' if len(self.braked) != 1 else ''} {', '.join(self.braked) or 'none'} braked)"
        same = "n/a" if self.sim_error is None else ("yes" if self.sim_error <= 1e-9 else f"no ({self.sim_error:.2g} m)")
        return f"| {self.attack.name} | {self.attack.what} | {self.sent} | **{self.outcome}** | {counted} | {goals} | {same} | {self.rc} | {self.wall_s:.0f} |"


HEADER = (
    "| attack | what the outsider sends | messages | outcome | counted (all nodes) | goals | lockstep = sim | rc | wall s |\n"
    "|---|---|---|---|---|---|---|---|---|"
)


def discover(session: zenoh.Session, known: set[str], timeout_s: float = 60.0) -> str:
    """The id of a run not in ``known``, from the key of its world status (what anyone on the router sees)."""
    sub = session.declare_subscriber(f"{keys.ROOT}/*/world/status", zenoh.handlers.FifoChannel(1024))
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.01)  # bounded poll
                continue
            run = str(s.key_expr).split("/")[1]
            if run not in known:
                return run
        raise TimeoutError(f"no new run's status within {timeout_s:g} s")
    finally:
        sub.undeclare()


def goals_failed(g: dict) -> list[str]:
    bad = []
    if g.get("collisions"):
        bad.append(f"{g['collisions']} ticks with a collision")
    if not g.get("connected"):
        bad.append("disconnected")
    for k in ("t_heading_s", "t_speed_s"):
        if g.get(k) is None:
            bad.append(f"{k} never reached")
    return bad


def counted(mcap: Path, reasons: tuple[str, ...]) -> dict[str, int]:
    """The attack's reasons as the recorded health counters of every node say, summed over nodes."""
    from zflock.tools.analyze import analyze

    suffixes = {r.split("_", 1)[1] for r in reasons}  # the recorder counts them as invalid_<reason>
    total: dict[str, int] = {}
    for counters in analyze(mcap).replay.health.values():
        for k, v in counters.items():
            if v and "." not in k and (k in reasons or (k.startswith("invalid_") and k.removeprefix("invalid_") in suffixes)):
                total[k] = total.get(k, 0) + v
    return total


def sim_error(mcap: Path, scn: Scenario) -> float:
    from zflock.recording import open_recording

    rec = open_recording(mcap)
    ref = simulate(scn, keep_trajectory=True).trajectory
    got = np.full(ref.shape[:2] + (2,), np.nan)
    for _t, m in rec.decoded([keys.channel(keys.odom(rec.info.run, 0))]):
        if m.tick < got.shape[0]:
            got[m.tick, m.id] = (m.x, m.y)
    err = np.abs(got - ref[..., :2])
    return float("inf") if np.isnan(err).any() else float(err.max())


def _conf(endpoint: str, secure: Path | None, user: str) -> zenoh.Config:
    """A client of ``endpoint``: plain, or with ``user``'s credentials of a secured deployment."""
    if secure is None:
        return client_config(endpoint)
    conf = zenoh.Config.from_file(str(secure / f"{user}.json5"))
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(["tls/" + endpoint.removeprefix("tcp/")]))
    return conf


def run_attack(att: Attack, scenario: str, duration: float, out: Path, endpoint: str, known: set[str], secure: Path | None = None) -> Row:
    """One fresh run under ``att``; plain, or ``secure`` with the attacker holding robot 3's credentials
    (and a leaked read-only recorder credential to watch the run with)."""
    scn = load_scenario(scenario, duration=duration, mode=att.mode)
    folder = out / att.name
    argv = [*CLI, "run", scenario, "--duration", repr(duration), "--mode", att.mode, "--out", str(folder), "--json", "--connect", endpoint]
    argv += ["--local-robots", str(scn.robots - 1)] if att.one_short else []
    argv += ["--secure", str(secure)] if secure else []
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=open(out / f"{att.name}.err", "wb"))
    sent, stdout = 0, b""
    try:
        with open_session(_conf(endpoint, secure, "robot3")) as session, open_session(_conf(endpoint, secure, "recorder")) as eyes:
            run = discover(eyes, known)
            known.add(run)
            o = Outsider(session, run, scn, watcher=eyes)
            o.watch()
            deadline = time.monotonic() + 120
            while not att.one_short and (o.tick < START_TICK or len(o.odom) < scn.robots) and time.monotonic() < deadline:
                time.sleep(0.01)  # bounded poll: the flock under way
            sent = att.fn(o)
            stdout, _ = proc.communicate(timeout=300)  # our tokens stay until the run is over
            o.tokens.clear()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return _row(att, scn, folder, stdout, sent, proc.returncode, time.monotonic() - t0, secure is not None)


def _row(att: Attack, scn: Scenario, folder: Path, stdout: bytes, sent: int, rc: int, wall: float, secure: bool) -> Row:
    try:
        g = json.loads(stdout.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        g = {}
    mcaps = sorted(folder.glob("*/run.mcap"))
    mcap = mcaps[-1] if mcaps else None
    same = None if att.robot_lost or att.mode != "lockstep" or mcap is None else sim_error(mcap, scn)
    found = counted(mcap, att.reasons) if mcap else {}
    braked = sorted(g.get("braking", {}).get("robots", {}), key=int)
    return Row(att, sent, found, goals_failed(g) if g else ["no result"], same, rc, wall, secure, braked)


def no_credentials(endpoint: str, secure: Path) -> str:
    """A session without credentials (it has the CA, even): the router refuses it; returns the markdown row."""
    conf = zenoh.Config.from_file(str(secure / "recorder.json5"))
    conf.insert_json5("transport/auth/usrpwd", "{}")
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(["tls/" + endpoint.removeprefix("tcp/")]))
    t0 = time.monotonic()
    try:
        with zenoh.open(conf):
            what, outcome = "connected", "believed"
    except zenoh.ZError as exc:
        what, outcome = f"cannot connect: {str(exc).split(' at ')[0]}", "refused (router)"
    return f"| no-credentials | a session with the CA but no user/password | 1 | **{outcome}** | {what} ({time.monotonic() - t0:.1f} s) | n/a | n/a | - | - |"


def _wait_listening(endpoint: str, timeout_s: float) -> None:
    """Until the router at ``endpoint`` (tcp/HOST:PORT) accepts TCP connections (bounded poll)."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            socket.create_connection((host, int(port)), timeout=0.5).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no router listening on {endpoint} after {timeout_s:g} s") from None
            time.sleep(0.1)  # bounded poll of the listener


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", nargs="?", default="paper-free", help="built-in name or TOML path (default paper-free)")
    p.add_argument("--attack", action="append", choices=[a.name for a in ATTACKS], help="only this attack, repeatable (default: all)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="simulated seconds of each run (default 20)")
    p.add_argument("--out", type=Path, default=Path("runs/attacks"), metavar="DIR", help="runs and logs go here (default runs/attacks)")
    p.add_argument(
        "--secure", type=Path, metavar="DIR",
        help="attack secured runs (`zflock secure init DIR`): the attacker holds robot 3's credentials",
    )


def run(args: argparse.Namespace) -> int:
    chosen = [a for a in ATTACKS if (not args.attack or a.name in args.attack) and not (args.secure and a.one_short)]
    args.out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    secure = [] if args.secure is None else ["--secure", str(args.secure.resolve())]
    router = subprocess.Popen([*CLI, "router", "-l", endpoint, *secure], stdout=subprocess.DEVNULL, stderr=open(args.out / "router.log", "wb"))
    rows = []
    try:
        _wait_listening(endpoint, 60.0)  # a secured router on a loaded machine takes seconds
        known: set[str] = set()
        print(HEADER, flush=True)
        if args.secure:
            print(no_credentials(endpoint, args.secure.resolve()), flush=True)
        for att in chosen:
            row = run_attack(att, args.scenario, args.duration, args.out, endpoint, known, args.secure and args.secure.resolve())
            rows.append(row)
            print(row.markdown(), flush=True)
    finally:
        router.terminate()
        router.wait(10)
    ok = all(r.outcome != "believed" and not r.goals_failed and r.rc == 0 for r in rows)
    return 0 if ok else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="zflock attack", description=__doc__.splitlines()[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
