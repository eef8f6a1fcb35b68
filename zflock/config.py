"""Scenario configuration: msgspec Structs loaded from TOML, validated on load.

A scenario is every parameter of the paper plus the initial state and the runtime settings.
Unknown keys and out-of-range values are refused with a message naming the key (msgspec
reports the path, e.g. ``$.params.R0``). Built-in scenarios live in ``zflock/scenarios/*.toml``;
anything that takes a scenario takes a built-in name or a path.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import msgspec
from msgspec import Meta, Struct

from zflock.controller_conf import Controller, check_ttl
from zflock.errors import ScenarioError
from zflock.faults import Faults, with_faults  # noqa: F401 - with_faults re-exported: the [faults] table lives there

# Finite values are bounded too: a scenario with x = 1e308 or R0 = 1e300 is refused with the
# key named (msgspec's path), rather than overflowing the laws or the arena checks later.
BIG = 1e9
Positive = Annotated[float, Meta(gt=0, le=BIG)]
NonNegative = Annotated[float, Meta(ge=0, le=BIG)]
Coord = Annotated[float, Meta(ge=-1e7, le=1e7)]  # a position [m]
Angle = Annotated[float, Meta(ge=-1e6, le=1e6)]  # a heading [rad] (continuous, never wrapped)
Rate = Annotated[float, Meta(ge=-1e4, le=1e4)]  # a speed or turn rate [m/s, rad/s]


class _Conf(Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    def __post_init__(self) -> None:
        # NaN passes no Meta bound but must not pass at all; +-inf only where a bound allows it.
        for name in self.__struct_fields__:
            value = getattr(self, name)
            values = value if isinstance(value, tuple) else (value,)
            for v in values:
                if isinstance(v, float) and math.isnan(v):
                    raise ValueError(f"{name} is NaN")
                if isinstance(v, float) and math.isinf(v) and name not in _INFINITE_OK:
                    raise ValueError(f"{name} must be finite")


_INFINITE_OK = {"u_max", "tau_max"}


class LawParams(_Conf):
    """Parameters of the coordination function, saturations and heading law (paper, SIMULATION)."""

    r0: Positive = 1.0  # collision radius; U -> U_M as r -> r0+
    a: Positive = 3.0  # start of the dead zone [a, A]
    A: Positive = 6.0  # end of the dead zone
    R0: Positive = 8.0  # cohesion radius; U -> U_M as r -> R0-
    U_M: Positive = 15.0  # maximum of U (also the theorem's energy bound)
    eps1: Positive = 1.0  # initial-graph lower hysteresis, r0 <= eps1 < a
    eps2: Positive = 2.0  # edge-creation margin, 0 < eps2 <= R0 - a
    L1: Positive = 1.0  # sigma1 is the identity on [-L1, L1] ...
    M1: Positive = 1.0  # ... and bounded by M1
    L2: Positive = 1.0
    M2: Positive = 1.0
    k_theta: Positive = 1.5
    theta_r: Angle = math.pi / 2  # desired flock heading at t = 0 [rad]
    theta_r_rate: Rate = 0.0  # its constant rate [rad/s]: theta_r(t) = theta_r + rate * t
    sensing_range: Positive = 3.0  # a robot senses an obstacle whose surface is closer than this [m]

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (self.r0 < self.a <= self.A < self.R0):
            raise ValueError("need r0 < a <= A < R0 (params.r0, params.a, params.A, params.R0)")
        if not (self.r0 <= self.eps1 < self.a):
            raise ValueError("need r0 <= eps1 < a (params.eps1)")
        if not (self.eps2 <= self.R0 - self.a):
            raise ValueError("need 0 < eps2 <= R0 - a (params.eps2)")
        if self.L1 > self.M1:
            raise ValueError("need L1 <= M1 (params.L1)")
        if self.L2 > self.M2:
            raise ValueError("need L2 <= M2 (params.L2)")

    @property
    def R(self) -> float:
        """Communication / graph range R = R0 (paper, MAIN RESULTS)."""
        return self.R0


class Leader(_Conf):
    """Robot ``id`` drives the flock at ``v_r`` while it senses no obstacle (obstacle study)."""

    id: Annotated[int, Meta(ge=0)] = 0
    v_r: Rate = 0.2


class Obstacle(_Conf):
    x: Coord
    y: Coord
    radius: Positive


class Limits(_Conf):
    """Actuator limits the world applies (clips are counted). Infinite by default: the laws are
    bounded by design, so the paper's studies never clip."""

    u_max: Annotated[float, Meta(gt=0)] = math.inf
    tau_max: Annotated[float, Meta(gt=0)] = math.inf


class Arena(_Conf):
    """What is physically plausible: every state, odometry and command a node receives is checked
    against it (``zflock.nodes.plausibility``), and a start outside it is refused. Generous by
    default (the paper's studies stay within 25 m, 1 m/s and 5 rad/s); a real site sets its own."""

    half_size: Annotated[float, Meta(gt=0, le=1e7)] = 10_000.0  # every robot has |x|, |y| <= this [m]
    v_max: Annotated[float, Meta(gt=0, le=1e4)] = 20.0  # |v| of any robot [m/s]
    w_max: Annotated[float, Meta(gt=0, le=1e4)] = 20.0  # |w| of any robot [rad/s]
    cmd_max: Annotated[float, Meta(gt=0, le=1e12)] = 1e6  # |u|, |tau| of any command


class Timing(_Conf):
    dt: Annotated[float, Meta(gt=0, le=1.0)] = 0.01  # integration / lockstep tick [s]
    duration: Annotated[float, Meta(gt=0, le=1e6)] = 100.0  # simulated time [s]


class Runtime(_Conf):
    """How the distributed runtime runs this scenario (ignored by ``zflock sim``)."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    control_hz: Annotated[float, Meta(gt=0, le=10_000)] = 50.0  # realtime robot control loop
    world_hz: Annotated[float, Meta(gt=0, le=10_000)] = 100.0  # realtime world integration
    time_scale: Annotated[float, Meta(gt=0, le=1000)] = 1.0  # simulated s per wall s (realtime)
    cell_size: Positive = 3.0  # side of a key-space grid cell [m]; 3 m / 1 m margin: 8.8 states heard, not 11.6 (4 m / 2 m)
    subscribe_margin: NonNegative = 1.0  # cells cover range + margin; re-subscribe after margin/2 [m]
    stale_after: Positive = 0.5  # realtime: a neighbour state older than this is ignored [s]
    # Realtime: the world brakes a robot whose latest command is older than this [s]; not
    # stale_after: on 2 loaded cores commands lag up to ~1.4 s, and braking at 0.5 s stopped
    # bodies mid-flock (min distance 0.96 < r0 in the obstacle study).
    brake_after: Positive = 2.0
    # Lockstep: a robot whose command has not come within this many wall seconds is declared dead
    # (braked to rest by the world, world.tick.world_commands) and the run goes on. Well above the robots' 1 s wait for a dead
    # neighbour, and above the stall of robots starved by a 10,000 msg/s flood on 2 cores (3 s seen).
    robot_timeout: Annotated[float, Meta(gt=0, le=3600)] = 10.0
    # A lost world (or a link to it) is waited out this many wall seconds: robots brake and wait
    # for a world of their run to return, the recorder keeps its file open; only then do they end.
    run_timeout: Annotated[float, Meta(gt=0, le=86_400)] = 120.0


class CirclesLayout(_Conf, tag="circles", tag_field="layout"):
    """The paper's start: x_i = G sin(pi (i-1)/G + pi), y_i = G cos(...), G = 4 for i < 6 else 8."""

    robots: Annotated[int, Meta(ge=1, le=1_000_000)] = 15
    theta_range: tuple[Angle, Angle] = (-math.pi, math.pi)
    speed_range: tuple[Rate, Rate] = (0.0, 1.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("theta_range", "speed_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: lower end {lo} above upper end {hi}")


class RandomLayout(_Conf, tag="random", tag_field="layout"):
    """Seeded random start: each new robot within link range of an earlier one (connected G(0)),
    at least ``spacing`` from all."""

    robots: Annotated[int, Meta(ge=1, le=1_000_000)] = 30
    spacing: Positive = 3.5  # minimum pairwise distance [m]
    link: Positive = 5.5  # each robot is placed within this of an earlier one [m]; < R0 - eps2
    theta_range: tuple[Angle, Angle] = (-math.pi, math.pi)
    speed_range: tuple[Rate, Rate] = (0.0, 1.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.link <= self.spacing:
            raise ValueError(f"link {self.link} must exceed spacing {self.spacing}")
        for name in ("theta_range", "speed_range"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"{name}: lower end {lo} above upper end {hi}")


class RobotStart(_Conf, array_like=False):
    x: Coord
    y: Coord
    theta: Angle = 0.0
    v: Rate = 0.0
    w: Rate = 0.0


class ExplicitLayout(_Conf, tag="explicit", tag_field="layout"):
    """A start given robot by robot (e.g. replayed from a recording)."""

    robot: list[RobotStart]


Layout = CirclesLayout | RandomLayout | ExplicitLayout


class Scenario(_Conf):
    name: str = "custom"
    description: str = ""
    seed: Annotated[int, Meta(ge=0, le=2**63 - 1)] = 0
    params: LawParams = LawParams()
    timing: Timing = Timing()
    limits: Limits = Limits()
    runtime: Runtime = Runtime()
    controller: Controller = Controller()  # "plain" (the paper's law) or "robust" (agent/robust.py)
    arena: Arena = Arena()
    leader: Leader | None = None
    obstacles: list[Obstacle] = []
    init: Layout = CirclesLayout()
    faults: Faults | None = None  # None: a perfect radio (the paper's scenarios)

    def __post_init__(self) -> None:
        super().__post_init__()
        n = robot_count(self.init)
        if self.leader is not None and self.leader.id >= n:
            raise ValueError(f"leader.id {self.leader.id} is not a robot id (0..{n - 1})")
        _check_in_arena(self)
        if self.faults is not None:
            self.faults.check(self.runtime.mode, n)
        rt = self.runtime
        check_ttl(self.controller, self.faults, rt.mode, self.timing.dt, rt.time_scale, rt.control_hz)

    @property
    def ticks(self) -> int:
        return int(round(self.timing.duration / self.timing.dt))

    @property
    def robots(self) -> int:
        return robot_count(self.init)


def _check_in_arena(scn: Scenario) -> None:
    """Starts and obstacles inside the arena, start speeds within its limits: else the run's own
    states would be refused as implausible."""
    ar = scn.arena
    where: list[tuple[str, float, float]] = []  # (key, value, bound)
    if isinstance(scn.init, ExplicitLayout):
        for i, r in enumerate(scn.init.robot):
            k = f"init.robot[{i}]"
            where += [(f"{k}.x", r.x, ar.half_size), (f"{k}.y", r.y, ar.half_size), (f"{k}.v", r.v, ar.v_max), (f"{k}.w", r.w, ar.w_max)]
    else:
        lo, hi = scn.init.speed_range
        where += [("init.speed_range", lo, ar.v_max), ("init.speed_range", hi, ar.v_max)]
    for i, o in enumerate(scn.obstacles):
        where += [(f"obstacles[{i}].x", o.x, ar.half_size), (f"obstacles[{i}].y", o.y, ar.half_size)]
    for key, value, bound in where:
        if abs(value) > bound:
            raise ValueError(f"{key} = {value!r} is outside the arena's limit {bound!r} (arena.half_size, v_max, w_max)")


def robot_count(layout: Layout) -> int:
    return len(layout.robot) if isinstance(layout, ExplicitLayout) else layout.robots


BUILTINS_PACKAGE = "zflock.scenarios"


def builtin_names() -> list[str]:
    return sorted(
        p.name.removesuffix(".toml")
        for p in resources.files(BUILTINS_PACKAGE).iterdir()
        if p.name.endswith(".toml")
    )


def scenario_text(name_or_path: str | Path) -> tuple[str, str]:
    """Return (TOML text, where it came from) for a built-in name or a file path."""
    name = str(name_or_path)
    if name in builtin_names():
        return resources.files(BUILTINS_PACKAGE).joinpath(f"{name}.toml").read_text(), f"built-in {name}"
    path = Path(name)
    if not path.is_file():
        raise ScenarioError(
            f"no scenario {name!r}: not a built-in ({', '.join(builtin_names())}) and no such file"
        )
    try:
        return path.read_text(), str(path)
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from exc


def parse_scenario(text: str, origin: str = "<string>") -> Scenario:
    try:
        return msgspec.toml.decode(text, type=Scenario)
    except msgspec.ValidationError as exc:
        raise ScenarioError(f"{origin}: {exc}") from exc
    except (msgspec.DecodeError, ValueError) as exc:  # TOML syntax errors
        raise ScenarioError(f"{origin}: not valid TOML: {exc}") from exc


def with_overrides(
    scn: Scenario,
    *,
    seed: int | None = None,
    robots: int | None = None,
    duration: float | None = None,
    mode: str | None = None,
    controller: str | None = None,
) -> Scenario:
    """Apply the command line's ``--seed``/``--robots``/``--duration``/``--mode``/``--controller``; validated like a file.

    The changed tree goes back through ``msgspec.convert``, which checks every constraint and
    ``__post_init__`` rule a TOML file meets (no text round trip).
    """
    if seed is robots is duration is mode is controller is None:
        return _at_least_one_tick(scn)
    tree = msgspec.to_builtins(scn)
    if seed is not None:
        if not 0 <= seed < 2**63:
            raise ScenarioError(f"--seed {seed}: must be in [0, 2**63)")
        tree["seed"] = seed
    if robots is not None:
        if isinstance(scn.init, ExplicitLayout):
            raise ScenarioError("--robots cannot change an explicit layout")
        if not 1 <= robots <= 1_000_000:
            raise ScenarioError(f"--robots {robots}: must be in [1, 1000000]")
        tree["init"]["robots"] = robots
    if duration is not None:
        if not 0 < duration <= 1e6:
            raise ScenarioError(f"--duration {duration}: must be in (0, 1e6] seconds")
        tree["timing"]["duration"] = duration
    if mode is not None:
        tree["runtime"]["mode"] = mode
    if controller is not None:  # plain | robust; a bad kind is refused by convert, naming the key
        tree["controller"]["kind"] = controller
    try:
        scn = msgspec.convert(tree, Scenario)
    except msgspec.ValidationError as exc:  # e.g. a leader id beyond the new robot count
        raise ScenarioError(f"command line: {exc}") from exc
    return _at_least_one_tick(scn)


def _at_least_one_tick(scn: Scenario) -> Scenario:
    if scn.ticks < 1:
        raise ScenarioError(f"duration {scn.timing.duration} s is shorter than one tick (dt = {scn.timing.dt} s)")
    return scn


def load_scenario(name_or_path: str | Path, **overrides: object) -> Scenario:
    """A built-in or a file, with ``with_overrides`` applied (seed, robots, duration, mode)."""
    text, origin = scenario_text(name_or_path)
    return with_overrides(parse_scenario(text, origin), **overrides)


def to_toml(scn: Scenario) -> str:
    """The full scenario as TOML (recorded in every MCAP file; ``load`` of it gives ``scn`` back).

    A default ``[controller]`` (plain) is left out, as a perfect radio's ``[faults]`` is: the paper's
    scenarios and their recordings' metadata read as they did before the table existed."""
    tree = msgspec.to_builtins(scn)
    if scn.controller == Controller():
        del tree["controller"]
    return _toml_dump(tree)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            return "nan"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return msgspec.json.encode(v).decode()  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_dump(d: dict, prefix: str = "") -> str:
    # Scalars first, then tables, then arrays of tables: the order TOML requires.
    lines: list[str] = []
    tables: list[tuple[str, dict]] = []
    arrays: list[tuple[str, list]] = []
    for k, v in d.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}{k}"
        out += f"\n\n[{name}]\n" + _toml_dump(v, name + ".")
    for k, items in arrays:
        name = f"{prefix}{k}"
        for item in items:
            out += f"\n\n[[{name}]]\n" + _toml_dump(item, name + ".")
    return out.strip() + "\n"
