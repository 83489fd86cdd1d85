"""Trajectory pictures like the paper's figures 3 to 6, as PNG or SVG bytes (matplotlib, Agg).

Each agent's path in its own colour, a hollow disk where it started and a filled one where it
ended; the rings of radius R_k around the landmarks, dashed, with their slots as crosses; embodied
landmarks as dark disks, a formation's unembodied marker as a star; obstacles grey; the walls as
the frame. No pyplot: a Figure per call is thread-safe inside a worker.
"""

from __future__ import annotations

import io
from typing import cast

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


def _draw(
    ax,
    spec: ScenarioSpec,
    paths: np.ndarray,
    landmarks: np.ndarray,
    obstacles: np.ndarray,
    slots: np.ndarray,
    title: str,
) -> None:
    """paths (T + 1, n, 2); a single row draws one moment."""
    half = spec.map_size / 2
    ax.add_patch(
        Rectangle((-half, -half), spec.map_size, spec.map_size, fill=False, lw=1.5, ec="black")
    )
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
    _draw(
        ax,
        rec.spec,
        pos,
        rec.landmarks,
        rec.obstacles,
        rec.slots,
        _title(rec.spec, len(pos) - 1, rec.success),
    )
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
    _draw(
        ax,
        spec,
        state.pos[env][None],
        state.landmarks[env],
        state.obstacles[env],
        slots[env],
        title,
    )
    canvas = cast(FigureCanvasAgg, fig.canvas)  # _figure attached an Agg canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def observation_picture(
    spec: ScenarioSpec, state: State, slot_pos: np.ndarray, agent: int, env: int = 0
) -> bytes:
    """PNG of one agent's observation: the world with its fine and coarse windows, then each
    grid channel as the agent sees it (docs/observation.md is drawn with this)."""
    from matplotlib.patches import Rectangle as Rect

    from sim.observation import CHANNELS, COARSE, GRID, VECTOR, fine_cell, observe

    obs = observe(spec, state, slot_pos)
    fig = Figure(figsize=(13, 5.6), dpi=100)
    FigureCanvasAgg(fig)
    grid_spec = fig.add_gridspec(2, 6, width_ratios=[2.2, 1, 1, 1, 1, 1.5])
    ax = fig.add_subplot(grid_spec[:, 0])
    _draw(
        ax,
        spec,
        state.pos[env][None],
        state.landmarks[env],
        state.obstacles[env],
        slot_pos[env],
        f"agent {agent}: fine (solid) and coarse (dotted) windows",
    )
    p = state.pos[env, agent]
    ax.add_patch(Circle(p, spec.agent_radius * 1.6, fill=False, lw=2, ec="black", zorder=7))
    fine = fine_cell(spec)
    for cell, style in ((fine, "-"), (fine * COARSE, ":")):
        side = GRID * cell
        ax.add_patch(
            Rect(p - side / 2, side, side, fill=False, ls=style, lw=1.2, ec="crimson", zorder=7)
        )
    ax.add_patch(
        Circle(p, spec.detection_radius, fill=False, ls="-.", lw=0.8, ec="crimson", zorder=7)
    )
    reach = GRID * fine * COARSE / 2 + 0.1
    half = spec.map_size / 2 + 0.1
    ax.set_xlim(min(-half, p[0] - reach), max(half, p[0] + reach))
    ax.set_ylim(min(-half, p[1] - reach), max(half, p[1] + reach))
    for c, name in enumerate(CHANNELS):
        a = fig.add_subplot(grid_spec[c // 4, 1 + c % 4])
        a.imshow(obs.grid[env, agent, c], origin="lower", vmin=0, vmax=1, cmap="viridis")
        a.set_title(f"{c}: {name}", fontsize=9)
        a.set_xticks([])
        a.set_yticks([])
    text = fig.add_subplot(grid_spec[:, 5])
    text.axis("off")
    values = "\n".join(
        f"{i:2d} {name:<13s} {v:+.3f}"
        for i, (name, v) in enumerate(zip(VECTOR, obs.vec[env, agent]))
    )
    neighbours = np.flatnonzero(obs.adj[env, agent])
    text.text(
        0,
        1,
        f"vector\n{values}\n\nadjacency row\n{list(map(int, neighbours))}",
        va="top",
        family="monospace",
        fontsize=9,
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _docs_pictures(folder: str) -> None:
    """The pictures docs/ shows, made from fixed seeds so they can be remade identically."""
    from pathlib import Path

    from sim.evaluation import SlotPolicy, evaluate
    from sim.spec import preset
    from sim.world import World

    out = Path(folder)
    spec = preset("containment-8", n_obstacles=1)
    world = World(spec, 1, seed=0)
    world.reset([5])
    for a in np.random.default_rng(0).integers(0, 5, (4, 1, spec.n_agents)):
        world.step(a)
    (out / "observation.png").write_bytes(
        observation_picture(spec, world.state, world._slots, agent=0)
    )
    for name in ("formation-15", "containment-14"):
        s = preset(name)
        _, (rec,) = evaluate(SlotPolicy(s), s, 1, record=1)
        (out / f"trajectory-{name}.png").write_bytes(trajectory_picture(rec, "png"))


if __name__ == "__main__":
    import sys

    _docs_pictures(sys.argv[1] if len(sys.argv) > 1 else "docs")
