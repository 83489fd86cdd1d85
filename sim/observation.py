"""Observations whose shape does not depend on n, m or L (docs/observation.md).

Per agent: a C x G x G egocentric grid (a fine view of what it detects within the detection
radius, a coarser view of landmarks, slots and walls), a small vector, and, per environment, the
communication adjacency for message passing and a global state for centralised critics.
Cells are in metres, not map fractions, so a policy meets the same geometry on a 3 m or a 6 m map.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim.assignment import slots as ring_slots
from sim.spec import ScenarioSpec
from sim.state import ACTION_VECTORS, State, solids

GRID = 9  # cells per side; odd so the agent sits on the centre cell
COARSE = 3  # a coarse cell is this many fine cells
CHANNELS = (
    "agents",  # fine: other agents within detection radius
    "solids",  # fine: obstacles and landmark bodies within detection radius
    "walls",  # fine: cells outside the map
    "slots",  # fine: ring slots within detection radius
    "landmarks_coarse",  # coarse: landmark centres
    "slots_coarse",  # coarse: all ring slots
    "walls_coarse",  # coarse: cells outside the map
)
VECTOR = (
    "last_vx", "last_vy",  # last move, in units of speed
    "landmark_dx", "landmark_dy",  # nearest landmark, metres
    "ring_gap",  # distance to that landmark's ring (negative inside), metres
    "ring_radius",  # its R_k, metres
    "slot_dx", "slot_dy",  # nearest slot, metres
    "wall_east", "wall_west", "wall_north", "wall_south",  # clearance / detection radius, <= 1
    "time",  # t / episode cap
    "neighbours",  # agents within communication radius / 10
)
N_CHANNELS, N_VECTOR = len(CHANNELS), len(VECTOR)
_C = (GRID - 1) / 2
_OFFS = (np.arange(GRID) - _C)  # cell centre offsets in cells


class Obs(NamedTuple):
    grid: np.ndarray  # (B, n, C, G, G) float32; row index grows with +y, column with +x
    vec: np.ndarray  # (B, n, V) float32
    adj: np.ndarray  # (B, n, n) bool; within communication radius, self included


def fine_cell(spec: ScenarioSpec) -> float:
    """Fine cell side: the grid's edge cells sit on the detection radius (0.2 m by default)."""
    return 2 * spec.detection_radius / (GRID - 1)


def _splat(out: np.ndarray, ch: int, rel: np.ndarray, keep: np.ndarray, cell: float) -> None:
    """Bilinear splat of points rel (B, n, P, 2) into out[:, :, ch]; keeps sub-cell positions."""
    u = rel / cell + _C
    lo = np.floor(u)
    frac = (u - lo).astype(np.float32)
    lo = lo.astype(np.int64)
    flat = out.reshape(-1)
    b_n = out.shape[0] * out.shape[1]
    base = (np.arange(b_n).reshape(out.shape[:2]) * N_CHANNELS + ch) * GRID * GRID
    base = np.broadcast_to(base[:, :, None], keep.shape)
    for dx in (0, 1):
        for dy in (0, 1):
            x, y = lo[..., 0] + dx, lo[..., 1] + dy
            w = (frac[..., 0] if dx else 1 - frac[..., 0]) * (frac[..., 1] if dy else 1 - frac[..., 1])
            ok = keep & (x >= 0) & (x < GRID) & (y >= 0) & (y < GRID)
            idx = base[ok] + y[ok] * GRID + x[ok]
            flat += np.bincount(idx, weights=w[ok], minlength=flat.size).astype(np.float32)


def observe(spec: ScenarioSpec, state: State, slot_pos: np.ndarray | None = None) -> Obs:
    pos, lm = state.pos, state.landmarks
    batch, n = pos.shape[:2]
    if slot_pos is None:
        slot_pos = ring_slots(spec, pos, lm)
    fine = fine_cell(spec)
    coarse = fine * COARSE
    det2 = spec.detection_radius**2
    grid = np.zeros((batch, n, N_CHANNELS, GRID, GRID), dtype=np.float32)

    rel_a = pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, j, 2): j seen from i
    d2_a = np.einsum("bijd,bijd->bij", rel_a, rel_a)
    others = ~np.eye(n, dtype=bool)
    _splat(grid, 0, rel_a, (d2_a <= det2) & others, fine)

    rel_s = slot_pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, slot, 2)
    d2_s = np.einsum("bisd,bisd->bis", rel_s, rel_s)
    _splat(grid, 3, rel_s, d2_s <= det2, fine)
    _splat(grid, 5, rel_s, np.ones_like(d2_s, dtype=bool), coarse)
    rel_l = lm[:, None, :, :] - pos[:, :, None, :]  # (B, i, m, 2)
    _splat(grid, 4, rel_l, np.ones(rel_l.shape[:3], dtype=bool), coarse)

    # Cell centres in world coordinates, (B, n, G, G, 2) split into x (columns) and y (rows).
    half = spec.map_size / 2
    for ch, cell in ((2, fine), (6, coarse)):
        cx = pos[:, :, 0, None] + _OFFS * cell  # (B, n, G)
        cy = pos[:, :, 1, None] + _OFFS * cell
        out_x = np.abs(cx) > half
        out_y = np.abs(cy) > half
        grid[:, :, ch] = out_y[:, :, :, None] | out_x[:, :, None, :]

    disks = solids(spec, state)
    if disks.shape[1]:
        rel_o = disks[:, None, :, :] - pos[:, :, None, :]  # (B, n, S, 2)
        seen = np.sqrt(np.einsum("bnsd,bnsd->bns", rel_o, rel_o)) <= spec.detection_radius + spec.obstacle_radius
        # Soft disk: 1 inside, falling to 0 over one cell at the rim.
        dx = _OFFS * fine - rel_o[..., 0, None]  # (B, n, S, G)
        dy = _OFFS * fine - rel_o[..., 1, None]
        d = np.sqrt(dy[..., :, None] ** 2 + dx[..., None, :] ** 2)  # (B, n, S, G, G)
        cover = np.clip((spec.obstacle_radius + fine / 2 - d) / fine, 0, 1)
        grid[:, :, 1] = (cover * seen[..., None, None]).max(axis=2)

    np.minimum(grid, 1.0, out=grid)

    vec = np.zeros((batch, n, N_VECTOR), dtype=np.float32)
    vec[..., 0:2] = ACTION_VECTORS[state.last_action]
    d_l = np.sqrt(np.einsum("bimd,bimd->bim", rel_l, rel_l))
    near = d_l.argmin(axis=2)[..., None]
    vec[..., 2:4] = np.take_along_axis(rel_l, near[..., None], axis=2)[:, :, 0]
    vec[..., 4] = np.take_along_axis(d_l, near, axis=2)[..., 0] - spec.ring_radius
    vec[..., 5] = spec.ring_radius
    near_s = d2_s.argmin(axis=2)[..., None]
    vec[..., 6:8] = np.take_along_axis(rel_s, near_s[..., None], axis=2)[:, :, 0]
    walls = np.stack([half - pos[..., 0], half + pos[..., 0], half - pos[..., 1], half + pos[..., 1]], -1)
    vec[..., 8:12] = np.minimum(walls - spec.agent_radius, spec.detection_radius) / spec.detection_radius
    vec[..., 12] = (state.t / spec.max_steps)[:, None]
    adj = d2_a <= spec.communication_radius**2
    vec[..., 13] = (adj.sum(axis=2) - 1) / 10.0
    return Obs(grid=grid, vec=vec, adj=adj)


def global_state(spec: ScenarioSpec, state: State) -> np.ndarray:
    """(B, 2n + 2m + 2L + 1) positions over the half map side, and time: for centralised critics."""
    half = spec.map_size / 2
    parts = [state.pos, state.landmarks, state.obstacles]
    flat = [p.reshape(p.shape[0], -1) / half for p in parts]
    flat.append((state.t / spec.max_steps)[:, None])
    return np.concatenate(flat, axis=1).astype(np.float32)
