"""The scenario's ``[controller]`` table: which controller every robot runs (``agent.brain``).

"plain" is the paper's law as it is; "robust" (``agent.robust``) remembers each neighbour's
newest state for ``ttl``, extrapolates it to the time of use, so a silent neighbour keeps its
edge, and clamps the commands to the theorem's bounds. A table of its own (like ``[faults]``)
so that ``zflock.config`` stays one screenful per concern; it sits in config's layer.
"""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta, Struct

from zflock.faults import Faults


class Controller(Struct, forbid_unknown_fields=True, frozen=True, kw_only=True):
    """``kind = "plain"`` (the default: the table is then left out of the scenario's TOML) or ``"robust"``."""

    kind: Literal["plain", "robust"] = "plain"
    # Robust: a neighbour's newest state is used until it is this old [simulated s]. It must exceed
    # the oldest a state can arrive (``check_ttl``): else every state expires unused. Bounded, so NaN fails too.
    ttl: Annotated[float, Meta(gt=0, le=10)] = 1.0


def check_ttl(c: Controller, faults: Faults | None, mode: str, dt: float, time_scale: float, control_hz: float) -> None:
    """ValueError for a robust TTL not above the oldest a state can arrive under ``faults``: with it
    every delayed state would expire unused and the robot would run with no neighbour at all."""
    if c.kind != "robust" or faults is None:
        return
    f = faults
    if mode == "lockstep":  # a state of tick t is used at t + 1 + delay + jitter (+ a reorder hold)
        age = (1 + f.delay_ticks + f.jitter_ticks + (f.reorder_hold_ticks if f.reorder else 0)) * dt
    else:  # wall ms -> simulated s, plus one control period
        age = (f.delay_ms + f.jitter_ms + (f.reorder_hold_ms if f.reorder else 0)) / 1000 * time_scale + 1 / control_hz
    if age >= c.ttl:
        raise ValueError(f"controller.ttl {c.ttl} s: a state can arrive {age:.3f} s old (faults' delay, jitter, reorder hold); raise the ttl")
