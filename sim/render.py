"""Trajectory pictures like the paper's figures 3 to 6, as PNG or SVG bytes (matplotlib, Agg).

Each agent's path in its own colour, a hollow disk where it started and a filled one where it
ended; the rings of radius R_k around the landmarks, dashed, with their slots as crosses; embodied
landmarks as dark disks, a formation's unembodied marker as a star; obstacles grey; the walls as
the frame. No pyplot: a Figure per call is thread-safe inside a worker.
"""

from __future__ import annotations

import io

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from sim.evaluation import Recording
from sim.spec import ScenarioSpec
from sim.state import State

FORMATS = {"png": "image/png", "svg": "image/svg+xml"}


def _colours(n: int) -> np.ndarray:
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return np.array([cmap(i % cmap.N) for i in range(n)])


def _draw(ax, spec: ScenarioSpec, paths: np.ndarray, landmarks: np.ndarray, obstacles: np.ndarray,
          slots: np.ndarray, title: str) -> None:
    """paths (T + 1, n, 2); a single row draws one moment."""
    half = spec.map_size / 2
    ax.add_patch(Rectangle((-half, -half), spec.map_size, spec.map_size, fill=False, lw=1.5, ec="black"))
    for o in obstacles:
        ax.add_patch(Circle(o, spec.obstacle_radius, color="0.55", zorder=2))
    for lm in landmarks:
        ax.add_patch(Circle(lm, spec.ring_radius, fill=False, ls="--", lw=0.8, ec="0.35", zorder=1))
        if spec.embodied_landmarks:
            ax.add_patch(Circle(lm, spec.obstacle_radius, color="0.2", zorder=2))
        else:
            ax.plot(*lm, marker="*", ms=12, color="0.2", zorder=3)
    ax.plot(slots[:, 0], slots[:, 1], "x", ms=5, mew=1.2, color="0.3", zorder=3)
    r = spec.agent_radius
    for i, c in enumerate(_colours(paths.shape[1])):
        p = paths[:, i]
        if len(p) > 1:
            ax.plot(p[:, 0], p[:, 1], "-", lw=1.2, color=c, alpha=0.9, zorder=4)
            ax.add_patch(Circle(p[0], r, fill=False, lw=1.2, ec=c, zorder=5))
        ax.add_patch(Circle(p[-1], r, color=c, zorder=6))
    pad = 0.05 * spec.map_size
    ax.set_xlim(-half - pad, half + pad)
    ax.set_ylim(-half - pad, half + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)


def _title(spec: ScenarioSpec, steps: int, success: bool) -> str:
    task = "Formation control" if spec.kind == "formation" else "Group containment"
    ending = f"success in {steps} steps" if success else f"no success in {steps} steps"
    return f"{task}, n = {spec.n_agents}, m = {spec.n_landmarks}, {spec.map_size:g} m map: {ending}"


def _figure() -> Figure:
    fig = Figure(figsize=(5.2, 5.2), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def trajectory_picture(rec: Recording, fmt: str = "png") -> bytes:
    """The whole episode as one picture; fmt is "png" or "svg"."""
    if fmt not in FORMATS:
        raise ValueError(f"fmt must be one of {sorted(FORMATS)}, got {fmt!r}")
    fig = _figure()
    ax = fig.add_subplot()
    pos = np.asarray(rec.pos)
    _draw(ax, rec.spec, pos, rec.landmarks, rec.obstacles, rec.slots, _title(rec.spec, len(pos) - 1, rec.success))
    fig.tight_layout()
    buf = io.BytesIO()
    # No date in the SVG, so one episode always gives the same bytes.
    fig.savefig(buf, format=fmt, metadata={"Date": None} if fmt == "svg" else None)
    return buf.getvalue()


def snapshot_rgb(spec: ScenarioSpec, state: State, slots: np.ndarray, env: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 picture of one environment now (PettingZoo's rgb_array render)."""
    fig = _figure()
    ax = fig.add_subplot()
    title = f"{spec.kind}, n = {spec.n_agents}, t = {int(state.t[env])}"
    _draw(ax, spec, state.pos[env][None], state.landmarks[env], state.obstacles[env], slots[env], title)
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
