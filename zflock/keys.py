"""Key-expression builders: the one place that knows the key space.

Everything of a run lives under ``zflock/<run>/``:

==============================================  =======================  ===========================
key                                             message                  who puts it
==============================================  =======================  ===========================
``zflock/<run>/state/<cx>/<cy>/<id>``           RobotState               robot, on its grid cell
``zflock/<run>/robot/<id>/odom``                Odometry                 world
``zflock/<run>/robot/<id>/beta``                ProjectionAgents         world (robots sensing)
``zflock/<run>/robot/<id>/cmd``                 Command                  robot
``zflock/<run>/robot/<id>/rx``                  RxLog                    older robots (now in Command)
``zflock/<run>/world/graph``                    Graph                    world
``zflock/<run>/world/status``                   WorldStatus              world
``zflock/<run>/world/scenario``                 RunSpec (queryable)      world answers ``get``
``zflock/<run>/health/<node>``                  Health                   every node
``zflock/<run>/alive/robot/<id>``               liveliness token         robot
``zflock/<run>/alive/<node>``                   liveliness token         world, recorder
==============================================  =======================  ===========================

Cells are squares of side ``cell_size`` indexed by ``floor(x / cell_size)``; a robot subscribes
to ``state/<cx>/<cy>/*`` for every cell that meets the disc of its communication range (plus a
margin), so Zenoh routing, not the receiver, drops the states of far robots.
"""

from __future__ import annotations

import math
import re
import secrets
import time
from typing import NamedTuple

ROOT = "zflock"
_RUN_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")

Cell = tuple[int, int]


def check_run(run: str) -> str:
    """A run id is one key chunk: letters, digits, ``_ . -`` (no ``/ * $ ? #``)."""
    if not _RUN_RE.match(run):
        raise ValueError(f"run id {run!r}: use 1-64 of A-Z a-z 0-9 _ . -")
    return run


def new_run_id(name: str) -> str:
    """A fresh run id ``<name>-<date>-<time>-<random>``: unique per run, one valid key chunk."""
    safe = re.sub(r"[^A-Za-z0-9_.\-]+", "-", name).strip("-.")[:32] or "run"
    return check_run(f"{safe}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}")


def run_prefix(run: str) -> str:
    return f"{ROOT}/{check_run(run)}"


def everything(run: str) -> str:
    return f"{run_prefix(run)}/**"


def state(run: str, cell: Cell, robot: int) -> str:
    return f"{run_prefix(run)}/state/{cell[0]}/{cell[1]}/{robot}"


def state_cell(run: str, cell: Cell) -> str:
    """Subscription to every robot's state in one cell."""
    return f"{run_prefix(run)}/state/{cell[0]}/{cell[1]}/*"


def robot_key(run: str, robot: int | str, leaf: str) -> str:
    return f"{run_prefix(run)}/robot/{robot}/{leaf}"


def odom(run: str, robot: int | str) -> str:
    return robot_key(run, robot, "odom")


def beta(run: str, robot: int | str) -> str:
    return robot_key(run, robot, "beta")


def cmd(run: str, robot: int | str) -> str:
    return robot_key(run, robot, "cmd")


def rx(run: str, robot: int | str) -> str:
    return robot_key(run, robot, "rx")


def graph(run: str) -> str:
    return f"{run_prefix(run)}/world/graph"


def status(run: str) -> str:
    return f"{run_prefix(run)}/world/status"


def scenario(run: str) -> str:
    """The world's queryable: a ``get`` (``?id=I`` for robot I's current state too) returns the run's RunSpec."""
    return f"{run_prefix(run)}/world/scenario"


def health(run: str, node: str) -> str:
    return f"{run_prefix(run)}/health/{node}"


def alive_robot(run: str, robot: int | str) -> str:
    return f"{run_prefix(run)}/alive/robot/{robot}"


def alive_node(run: str, node: str) -> str:
    return f"{run_prefix(run)}/alive/{node}"


class KeyInfo(NamedTuple):
    """What a concrete data key says: its run, the kind of message it carries, the robot it names."""

    run: str
    kind: str  # state, odom, beta, cmd, rx, graph, status, scenario, health
    robot: int | None  # the robot id the key names (None: world keys, health)
    node: str | None = None  # health/<node>


_WORLD_LEAVES = frozenset({"graph", "status", "scenario"})
_ROBOT_LEAVES = frozenset({"odom", "beta", "cmd", "rx"})


def parse(key: str) -> KeyInfo:
    """Split a data key of the key space; ValueError for anything else (a stranger's key)."""
    parts = key.split("/")
    n = len(parts)
    if n < 4 or parts[0] != ROOT:
        raise ValueError(f"{key!r} is not a zflock data key")
    run, area = parts[1], parts[2]
    if area == "state" and n == 6:
        return KeyInfo(run, "state", _robot_chunk(parts[5], key))
    if area == "robot" and n == 5 and parts[4] in _ROBOT_LEAVES:
        return KeyInfo(run, parts[4], _robot_chunk(parts[3], key))
    if area == "world" and n == 4 and parts[3] in _WORLD_LEAVES:
        return KeyInfo(run, parts[3], None)
    if area == "health" and n == 4:
        return KeyInfo(run, "health", None, parts[3])
    raise ValueError(f"{key!r} is not a zflock data key")


def _robot_chunk(chunk: str, key: str) -> int:
    if not chunk.isdigit() or len(chunk) > 8:  # isdigit: no sign, no spaces; 8 digits > any RobotId
        raise ValueError(f"{key!r}: {chunk!r} is not a robot id")
    return int(chunk)


def robot_id_from_key(key: str) -> int:
    """The robot id in ``.../robot/<id>/...``, ``.../alive/robot/<id>`` or ``.../state/<cx>/<cy>/<id>``."""
    parts = key.split("/")
    if len(parts) >= 6 and parts[2] == "state":
        return int(parts[5])
    return int(parts[parts.index("robot") + 1])


def channel(key: str) -> str:
    """The MCAP channel (topic) of a concrete key: the key with its robot id and cell as ``*``.

    So one channel carries one kind of message for all robots, named by the key expression that
    subscribes to exactly it (``zflock/<run>/robot/*/odom``, ``zflock/<run>/state/*/*/*``).
    """
    parts = key.split("/")
    if len(parts) >= 3 and parts[2] == "state":
        return "/".join(parts[:3] + ["*", "*", "*"])
    if len(parts) >= 5 and parts[2] == "robot":
        return "/".join(parts[:3] + ["*"] + parts[4:])
    if len(parts) >= 4 and parts[2] == "health":
        return "/".join(parts[:3] + ["*"])
    return key


def cell_of(x: float, y: float, cell_size: float) -> Cell:
    return (math.floor(x / cell_size), math.floor(y / cell_size))


def cells_in_range(x: float, y: float, radius: float, cell_size: float) -> set[Cell]:
    """Every cell whose square meets the closed disc of ``radius`` around (x, y)."""
    cx0, cx1 = math.floor((x - radius) / cell_size), math.floor((x + radius) / cell_size)
    cy0, cy1 = math.floor((y - radius) / cell_size), math.floor((y + radius) / cell_size)
    out: set[Cell] = set()
    r2 = radius * radius
    for cx in range(cx0, cx1 + 1):
        nx = min(max(x, cx * cell_size), (cx + 1) * cell_size)  # nearest point of the cell
        for cy in range(cy0, cy1 + 1):
            ny = min(max(y, cy * cell_size), (cy + 1) * cell_size)
            if (nx - x) ** 2 + (ny - y) ** 2 <= r2:
                out.add((cx, cy))
    return out
