"""The paper's figures of a run as PNG, an animation of the flock as GIF, and two runs overlaid.

Everything comes from an ``analysis.Analysis`` (so from the recording alone). matplotlib is imported
here, lazily, with the Agg backend: ``zflock analyze`` without ``--plots`` never loads it.
Headings are wrapped to (-pi, pi] for display only.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from zflock.agent import bounds
from zflock.errors import RecordingError
from zflock.tools.analysis.replay import Replay
from zflock.tools.analysis.report import Analysis
from zflock.world.neighbours import min_distance

MAX_POINTS = 3000  # samples per time series
MAX_LINES = 60  # robots drawn in the per-robot figures (evenly chosen beyond that)
LYAPUNOV_POINTS = 600  # V1 needs U per edge, the costliest series: sampled more sparsely
GIF_FRAMES = 100
GIF_FPS = 10
DPI = 110
ZOOM_SHARE = 0.9  # the zoomed view ends a little after this share of the series' change has happened
ZOOM_MIN_FRAC = 0.05  # ... and shows at least this fraction of the run


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _samples(count: int, at_most: int) -> np.ndarray:
    """Indices 0..count-1 thinned evenly to at most ``at_most`` (the last one kept)."""
    if count <= at_most:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, at_most).round().astype(np.int64))


def _shown_robots(n: int) -> np.ndarray:
    return _samples(n, MAX_LINES)


def seconds(rp: Replay) -> np.ndarray:
    return rp.t_ns * 1e-9


def theta_ref(rp: Replay) -> np.ndarray:
    p = rp.scn.params
    return p.theta_r + p.theta_r_rate * seconds(rp)


def min_distance_series(a: Analysis, idx: np.ndarray) -> np.ndarray:
    """d_min at tick indices ``idx`` (the vectorised per-tick values when analysis has them)."""
    if a.d_min is not None:
        return a.d_min[idx]
    rp = a.replay
    out = np.empty(idx.size)
    for n, k in enumerate(idx):
        here = rp.present[k]
        out[n] = min_distance(np.stack([rp.x[k, here], rp.y[k, here]], axis=1), rp.scn.params.R)
    return out


def lyapunov_series(rp: Replay, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V1 (bounds.lyapunov_v1 over the graph's directed edges, same-time distances) and the undirected edge count at ``idx``."""
    v1 = np.empty(idx.size)
    edges = np.empty(idx.size, dtype=np.int64)
    for n, k in enumerate(idx):
        src, dst = rp.edges(k)
        here = rp.present[k]
        keep = here[src] & here[dst]
        src, dst = src[keep], dst[keep]
        r = np.hypot(rp.x[k, src] - rp.x[k, dst], rp.y[k, src] - rp.y[k, dst])
        v1[n] = bounds.lyapunov_v1(r, rp.v[k, here], rp.scn.params)
        edges[n] = np.unique(np.minimum(src, dst) * rp.n + np.maximum(src, dst)).size
    return v1, edges


def zoom_window(t: np.ndarray, values: np.ndarray) -> float:
    """End of the zoomed view: a little past the time by which ZOOM_SHARE of all the series' change
    (summed |step|, columns of ``values``) has happened, and at least ZOOM_MIN_FRAC of the run."""
    if t.size < 3:
        return float(t[-1]) if t.size else 0.0
    change = np.nansum(np.abs(np.diff(values, axis=0)), axis=1)
    total = float(change.sum())
    end = float(t[-1])
    if total <= 0:
        return end
    k = int(np.searchsorted(np.cumsum(change), ZOOM_SHARE * total)) + 1
    return min(end, max(1.25 * float(t[min(k, t.size - 1)]), ZOOM_MIN_FRAC * end))


def robot_colours(plt, fig, axes, n: int, robots: np.ndarray):
    """One colour per robot id (viridis over 0..n-1) and a colour bar keyed by robot id."""
    import matplotlib as mpl

    cmap = plt.get_cmap("viridis")
    norm = mpl.colors.Normalize(vmin=0, vmax=max(n - 1, 1))
    bar = fig.colorbar(mpl.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, pad=0.02, fraction=0.05)
    bar.set_label("robot id")
    if n <= 20:
        bar.set_ticks(range(n))
    return [cmap(norm(i)) for i in robots]


def _per_robot(plt, rp: Replay, idx: np.ndarray, values: np.ndarray, ylabel: str, title: str, path: Path, ref: np.ndarray | None = None) -> Path:
    """Per-robot series: the whole run on the left, zoomed to where they change on the right, a colour bar of robot ids."""
    t = seconds(rp)[idx]
    robots = _shown_robots(rp.n)
    series = values[idx][:, robots]
    t_zoom = zoom_window(t, series)
    fig, (full, zoom) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True, layout="constrained")
    colours = robot_colours(plt, fig, [full, zoom], rp.n, robots)
    near = t <= t_zoom
    for ax, sel in ((full, slice(None)), (zoom, near)):
        for c in range(robots.size):
            ax.plot(t[sel], series[sel, c], lw=0.9, color=colours[c])
        if ref is not None:
            ax.plot(t[sel], ref[idx][sel], "k--", lw=1.2, label=r"$\theta_r$")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    if ref is not None:
        zoom.legend(loc="upper right")
    shown = "" if robots.size == rp.n else f" ({robots.size} of {rp.n} robots)"
    full.set(ylabel=ylabel, title=f"{title}{shown}: whole run")
    zoom.set(title=f"first {t_zoom:.3g} s ({ZOOM_SHARE:.0%} of the change)")
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _obstacle_patches(plt, rp: Replay):
    return [plt.Circle((o.x, o.y), o.radius, color="#8c564b", alpha=0.6) for o in rp.scn.obstacles]


def _segments(rp: Replay, k: int) -> np.ndarray:
    """Undirected edges at tick index k as (E, 2, 2) line segments."""
    src, dst = rp.edges(k)
    here = rp.present[k]
    keep = here[src] & here[dst] & (src != dst)
    pairs = np.unique(np.stack([np.minimum(src[keep], dst[keep]), np.maximum(src[keep], dst[keep])], axis=1), axis=0).reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    return np.stack([np.stack([rp.x[k, a], rp.y[k, a]], axis=1), np.stack([rp.x[k, b], rp.y[k, b]], axis=1)], axis=1)


def _leader(rp: Replay) -> int:
    return rp.scn.leader.id if rp.scn.leader is not None else -1


def trajectories(plt, rp: Replay, idx: np.ndarray, path: Path) -> Path:
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(7.8, 7))
    for patch in _obstacle_patches(plt, rp):
        ax.add_patch(patch)
    robots = _shown_robots(rp.n)
    colours = robot_colours(plt, fig, ax, rp.n, robots)
    for c, i in enumerate(robots):
        ax.plot(rp.x[idx, i], rp.y[idx, i], lw=0.8, color=colours[c], alpha=0.8)
    k0, k1 = 0, rp.ticks.size - 1
    ax.plot(rp.x[k0], rp.y[k0], "o", ms=3, color="grey", label="start")
    ax.add_collection(LineCollection(_segments(rp, k1), colors="0.4", linewidths=0.8, label="final edges"))
    here = rp.present[k1]
    ax.quiver(
        rp.x[k1, here], rp.y[k1, here], np.cos(rp.theta[k1, here]), np.sin(rp.theta[k1, here]),
        color="#1f77b4", scale=25, width=0.004, label="final headings",
    )
    lead = _leader(rp)
    if lead >= 0 and here[lead]:
        ax.plot(rp.x[k1, lead], rp.y[k1, lead], "*", ms=12, color="#d62728", label="leader")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"trajectories of {rp.n} robots, {seconds(rp)[-1]:.0f} s, final graph")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def animation(plt, rp: Replay, path: Path, progress: bool = False) -> Path:
    """The flock as a GIF: a camera following its centroid, headings as arrows, edges, obstacles."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.collections import LineCollection
    from tqdm import tqdm

    frames = _samples(rp.ticks.size, GIF_FRAMES)
    cx = np.nanmean(rp.x[frames], axis=1)
    cy = np.nanmean(rp.y[frames], axis=1)
    spread = np.nanmax(np.maximum(np.abs(rp.x[frames] - cx[:, None]), np.abs(rp.y[frames] - cy[:, None])))
    half = float(spread) + rp.scn.params.R / 2
    fig, ax = plt.subplots(figsize=(5, 5))
    for patch in _obstacle_patches(plt, rp):
        ax.add_patch(patch)
    edges = LineCollection([], colors="0.6", linewidths=0.8)
    ax.add_collection(edges)
    colors = np.where(np.arange(rp.n) == _leader(rp), "#d62728", "#1f77b4")
    arrows = ax.quiver(np.zeros(rp.n), np.zeros(rp.n), np.ones(rp.n), np.zeros(rp.n), color=colors, scale=20, width=0.006)
    ax.set_aspect("equal")
    ax.set(xlabel="x [m]", ylabel="y [m]")
    ax.grid(alpha=0.3)
    title = ax.set_title("")
    bar = tqdm(total=frames.size, disable=not progress, file=sys.stderr, desc="animation", unit="frame", dynamic_ncols=True)

    def draw(f: int):
        k = frames[f]
        here = rp.present[k]
        # Absent robots are parked on the centroid with zero-length arrows.
        x = np.where(here, rp.x[k], cx[f])
        y = np.where(here, rp.y[k], cy[f])
        arrows.set_offsets(np.stack([x, y], axis=1))
        arrows.set_UVC(np.where(here, np.cos(rp.theta[k]), 0.0), np.where(here, np.sin(rp.theta[k]), 0.0))
        edges.set_segments(_segments(rp, k))
        ax.set_xlim(cx[f] - half, cx[f] + half)
        ax.set_ylim(cy[f] - half, cy[f] + half)
        title.set_text(f"t = {rp.t_ns[k] * 1e-9:6.1f} s   {int(here.sum())} robots")
        bar.update(1)
        return arrows, edges, title

    anim = FuncAnimation(fig, draw, frames=frames.size, blit=False)
    anim.save(path, writer=PillowWriter(fps=GIF_FPS), dpi=80)
    bar.close()
    plt.close(fig)
    return path


def _series_figure(plt, path: Path, title: str, ylabel: str, curves, hline: tuple[float, str] | None = None, log: bool = False) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for t, y, label, style in curves:
        ax.plot(t, y, style, lw=1.1, label=label)
    if hline is not None:
        ax.axhline(hline[0], color="k", ls="--", lw=1, label=hline[1])
    if log:
        ax.set_yscale("log")
    ax.set(xlabel="t [s]", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def write_plots(a: Analysis, outdir: Path, *, progress: bool = False) -> list[Path]:
    """The paper's figures of one run plus the Lyapunov/edges figure and the animation; the files written."""
    plt = _pyplot()
    rp = a.replay
    outdir = Path(outdir)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"cannot write plots to {outdir}: {exc}") from exc
    p = rp.scn.params
    idx = _samples(rp.ticks.size, MAX_POINTS)
    t = seconds(rp)
    out = [
        _per_robot(
            plt, rp, idx, bounds.wrap_angle(rp.theta), r"$\theta_i$ [rad] (wrapped)", "orientation", outdir / "orientation.png",
            bounds.wrap_angle(theta_ref(rp)),
        ),
        _per_robot(plt, rp, idx, rp.v, r"$v_i$ [m/s]", "linear speed", outdir / "linear_speed.png"),
        _per_robot(plt, rp, idx, rp.w, r"$\omega_i$ [rad/s]", "angular speed", outdir / "angular_speed.png"),
        _per_robot(plt, rp, idx, rp.u, r"$u_i$ [m/s$^2$]", "speed control u (computed)", outdir / "u.png"),
        _per_robot(plt, rp, idx, rp.tau, r"$\tau_i$ [rad/s$^2$]", "steering control tau (computed)", outdir / "tau.png"),
        _series_figure(
            plt, outdir / "min_distance.png", "minimum distance among robots", "d_min [m]",
            [(t[idx], min_distance_series(a, idx), "d_min", "-")], (p.r0, f"r0 = {p.r0:g}"),
        ),
        trajectories(plt, rp, idx, outdir / "trajectories.png"),
    ]
    lidx = _samples(rp.ticks.size, LYAPUNOV_POINTS)
    v1, edges = lyapunov_series(rp, lidx)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    ax1.plot(t[lidx], v1, lw=1.1)
    ax1.axhline(p.U_M, color="k", ls="--", lw=1, label=f"U_M = {p.U_M:g}")
    ax1.set(ylabel=r"V1 [m$^2$/s$^2$]", title="Lyapunov energy V1 and graph edges")
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.step(t[lidx], edges, where="post", lw=1.1, color="#2ca02c")
    ax2.set(xlabel="t [s]", ylabel="undirected edges [count]")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(outdir / "lyapunov.png", dpi=DPI)
    plt.close(fig)
    out.append(outdir / "lyapunov.png")
    out.append(animation(plt, rp, outdir / "flock.gif", progress))
    return out


def _heading_error(rp: Replay) -> np.ndarray:
    err = np.abs(bounds.wrap_angle(rp.theta - theta_ref(rp)[:, None]))
    return np.nanmax(np.where(rp.present, err, np.nan), axis=1)


def _speed_spread(rp: Replay) -> np.ndarray:
    v = np.where(rp.present, rp.v, np.nan)
    return np.nanmax(v, axis=1) - np.nanmin(v, axis=1)


def compare_plots(a: Analysis, b: Analysis, outdir: Path) -> list[Path]:
    """Runs A and B overlaid: heading error, speed spread, minimum distance, V1; the files written."""
    plt = _pyplot()
    outdir = Path(outdir)
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"cannot write plots to {outdir}: {exc}") from exc
    runs = [(a, f"A: {a.replay.rec.path.name}", "-"), (b, f"B: {b.replay.rec.path.name}", "--")]

    def curves(fn, points=MAX_POINTS):
        out = []
        for an, label, style in runs:
            idx = _samples(an.replay.ticks.size, points)
            out.append((seconds(an.replay)[idx], fn(an, idx), label, style))
        return out

    r0 = a.replay.scn.params.r0
    return [
        _series_figure(plt, outdir / "compare_heading.png", "max heading error |wrap(theta_i - theta_r)|", "error [rad]",
                       curves(lambda an, idx: _heading_error(an.replay)[idx]), (0.01, "0.01 rad"), log=True),
        _series_figure(plt, outdir / "compare_speed.png", "speed spread max v - min v", "spread [m/s]",
                       curves(lambda an, idx: _speed_spread(an.replay)[idx]), (0.01, "0.01"), log=True),
        _series_figure(plt, outdir / "compare_min_distance.png", "minimum distance among robots", "d_min [m]",
                       curves(min_distance_series), (r0, f"r0 = {r0:g}")),
        _series_figure(plt, outdir / "compare_lyapunov.png", "Lyapunov energy V1", r"V1 [m$^2$/s$^2$]",
                       curves(lambda an, idx: lyapunov_series(an.replay, idx)[0], LYAPUNOV_POINTS)),
    ]

