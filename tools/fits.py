"""Whether a flock fits on this machine: ``zflock run`` refuses one that does not, unless forced."""

from __future__ import annotations

from pathlib import Path

from zflock.errors import LaunchError

# Memory a run needs here: each robot process (Python, numpy, a Zenoh session) ~55 MB RSS,
# router + world + recorder + launcher ~250 MB. A flock that does not fit would swap or be
# OOM-killed half-way through spawning; refused up front unless --force.
ROBOT_RSS_MB = 55
BASE_RSS_MB = 250


def mem_available_mb(meminfo: Path = Path("/proc/meminfo")) -> float | None:
    """MemAvailable of this machine [MB], None where the kernel does not say."""
    try:
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_memory(robots: int, available_mb: float | None, force: bool) -> None:
    """LaunchError if ``robots`` local robot processes cannot fit in ``available_mb`` (unless ``force``)."""
    need = BASE_RSS_MB + ROBOT_RSS_MB * robots
    if available_mb is None or force or need <= available_mb:
        return
    fit = max(0, int((available_mb - BASE_RSS_MB) // ROBOT_RSS_MB))
    raise LaunchError(
        f"{robots} robot processes need about {need:.0f} MB ({ROBOT_RSS_MB} MB each + {BASE_RSS_MB} MB), but this machine has "
        f"{available_mb:.0f} MB available (about {fit} robots fit); start fewer here (--local-robots K, the rest on other "
        "machines) or pass --force"
    )
