"""What names a zflock recording: the ``zflock`` metadata record (``RunInfo``), the record and topic names, the invalid-sample record."""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field

import msgspec

import zflock
from zflock import keys
from zflock.config import Scenario, parse_scenario, to_toml
from zflock.errors import RecordingError, ScenarioError

METADATA_NAME = "zflock"
SUMMARY_NAME = "zflock.summary"
INVALID_TOPIC_LEAF = "_invalid"  # zflock/<run>/_invalid: payloads that failed validation, kept raw
SCENE_TOPIC_LEAF = "viz/scene"


class InvalidSample(msgspec.Struct, kw_only=True):
    """A sample that failed decoding or validation, kept so that nothing received is lost."""

    key: str
    error: str
    payload: str  # the raw bytes, latin-1 decoded (lossless)
    wall_ns: int


@dataclass
class RunInfo:
    run: str
    scenario_toml: str
    seed: int
    mode: str  # "sim", "lockstep", "realtime"
    epoch_ns: int  # wall clock at simulated t = 0
    robots: int
    version: str = zflock.__version__
    host: str = field(default_factory=socket.gethostname)
    started_ns: int = field(default_factory=time.time_ns)
    part: int = 1  # which file of the run this is: a restarted recorder writes part 2, 3, ... (recording.parts)

    def as_metadata(self) -> dict[str, str]:
        return {
            "run": self.run,
            "scenario_toml": self.scenario_toml,
            "seed": str(self.seed),
            "mode": self.mode,
            "epoch_ns": str(self.epoch_ns),
            "robots": str(self.robots),
            "zflock_version": self.version,
            "host": self.host,
            "started_ns": str(self.started_ns),
            "part": str(self.part),
        }

    @classmethod
    def from_metadata(cls, md: dict[str, str]) -> RunInfo:
        try:
            return cls(
                run=md["run"],
                scenario_toml=md["scenario_toml"],
                seed=int(md["seed"]),
                mode=md["mode"],
                epoch_ns=int(md["epoch_ns"]),
                robots=int(md["robots"]),
                version=md.get("zflock_version", "?"),
                host=md.get("host", "?"),
                started_ns=int(md.get("started_ns", "0")),
                part=int(md.get("part", "1")),
            )
        except (KeyError, ValueError) as exc:
            raise RecordingError(f"zflock metadata record is incomplete: {exc}") from exc

    @classmethod
    def for_scenario(cls, scn: Scenario, run: str, mode: str, epoch_ns: int | None = None) -> RunInfo:
        return cls(
            run=run,
            scenario_toml=to_toml(scn),
            seed=scn.seed,
            mode=mode,
            epoch_ns=time.time_ns() if epoch_ns is None else epoch_ns,
            robots=scn.robots,
        )

    def scenario(self) -> Scenario:
        """The recorded scenario, re-validated."""
        try:
            return parse_scenario(self.scenario_toml, f"recorded scenario of run {self.run!r}")
        except ScenarioError as exc:
            raise RecordingError(str(exc)) from exc


def scene_topic(run: str) -> str:
    return f"{keys.run_prefix(run)}/{SCENE_TOPIC_LEAF}"


def invalid_topic(run: str) -> str:
    return f"{keys.run_prefix(run)}/{INVALID_TOPIC_LEAF}"
