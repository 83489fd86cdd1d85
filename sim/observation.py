"""Observations whose shape does not depend on n, m or L (docs/observation.md).

Per agent: a C x G x G egocentric grid (a fine view of what it detects within the detection
radius, a coarser view of landmarks, slots and walls), a small vector, and, per environment, the
communication adjacency for message passing and a global state for centralised critics.
Cells are in metres, not map fractions, so a policy meets the same geometry on a 3 m or a 6 m map.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim import kernels
from sim.assignment import match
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
    "last_vx",
    "last_vy",  # last move, in units of speed
    "landmark_dx",
    "landmark_dy",  # nearest landmark, metres
    "ring_gap",  # distance to that landmark's ring (negative inside), metres
    "ring_radius",  # its R_k, metres
    "slot_dx",
    "slot_dy",  # nearest slot, metres
    "wall_east",
    "wall_west",
    "wall_north",
    "wall_south",  # clearance / detection radius, <= 1
    "time",  # t / episode cap
    "neighbours",  # agents within communication radius / 10
    "assigned_dx",
    "assigned_dy",  # the slot the team's optimal matching gives this agent (the reward's), metres
)
# Bumped whenever the layout above changes; every policy records the version it was trained on,
# and one trained on another version is refused with that reason (learn.training.load_policy).
VERSION = 2


def version_mismatch(version: int) -> str | None:
    """Why a policy trained on observation `version` cannot act on this one; None when it can."""
    if version == VERSION:
        return None
    return (
        f"this policy was trained on observation version {version}; this version of cogrl "
        f"observes version {VERSION} (docs/observation.md), so it must be trained again"
    )


N_CHANNELS, N_VECTOR = len(CHANNELS), len(VECTOR)
_C = (GRID - 1) / 2
_OFFS = np.arange(GRID) - _C  # cell centre offsets in cells


class Obs(NamedTuple):
    grid: np.ndarray  # (B, n, C, G, G) float32; row index grows with +y, column with +x
    vec: np.ndarray  # (B, n, V) float32
    adj: np.ndarray  # (B, n, n) bool; within communication radius, self included


def fine_cell(spec: ScenarioSpec) -> float:
    """Fine cell side: the grid's edge cells sit on the detection radius (0.2 m by default)."""
    return 2 * spec.detection_radius / (GRID - 1)


def observe(
    spec: ScenarioSpec,
    state: State,
    slot_pos: np.ndarray | None = None,
    out: Obs | None = None,
    assigned: np.ndarray | None = None,
) -> Obs:
    """Every agent's observation; `slot_pos` and `assigned` (the matching's slot index, (B, n))
    save recomputing them when the caller has them, `out` gives arrays of the right shapes to fill
    instead of new ones."""
    pos = np.ascontiguousarray(state.pos, dtype=np.float64)
    if slot_pos is None:
        slot_pos = ring_slots(spec, pos, state.landmarks)
    fine = fine_cell(spec)
    coarse = fine * COARSE
    batch, n = pos.shape[:2]
    if out is None:
        grid = np.empty((batch, n, N_CHANNELS, GRID, GRID), dtype=np.float32)
        vec = np.empty((batch, n, N_VECTOR), dtype=np.float32)
        adj = np.empty((batch, n, n), dtype=bool)
    else:
        grid, vec, adj = out  # every element is overwritten
    kernel = kernels.observe_threads if kernels.threaded(batch) else kernels.observe
    kernel(
        pos,
        np.ascontiguousarray(slot_pos, dtype=np.float64),
        np.ascontiguousarray(state.landmarks, dtype=np.float64),
        np.ascontiguousarray(solids(spec, state), dtype=np.float64),
        ACTION_VECTORS[state.last_action],
        state.t / spec.max_steps,
        _OFFS * fine,
        _OFFS * coarse,
        fine,
        coarse,
        spec.detection_radius,
        spec.communication_radius,
        spec.obstacle_radius,
        spec.map_size / 2,
        spec.agent_radius,
        spec.ring_radius,
        grid,
        vec,
        adj,
    )
    # The matching the reward pays for (docs/scenarios.md, "Slots and assignment"), written after the kernel, which fills the
    # 14 fields before these. Without it an agent at a ring with more agents than slots cannot tell
    # whether it is the one the other ring needs (docs/decisions.md, "The observation carries").
    if assigned is None:
        _, assigned = match(pos, slot_pos)
    vec[..., 14:16] = np.take_along_axis(slot_pos, assigned[..., None], axis=1) - pos
    return Obs(grid=grid, vec=vec, adj=adj) if out is None else out


def state_dim(spec: ScenarioSpec) -> int:
    """The width of global_state's rows: 2n + 2m + 2L + 1."""
    assert spec.n_obstacles is not None  # ScenarioSpec.__post_init__ resolves None
    return 2 * (spec.n_agents + spec.n_landmarks + spec.n_obstacles) + 1


def global_state(spec: ScenarioSpec, state: State) -> np.ndarray:
    """(B, 2n + 2m + 2L + 1) positions over the half map side, and time: for centralised critics."""
    half = spec.map_size / 2
    parts = [state.pos, state.landmarks, state.obstacles]
    flat = [p.reshape(p.shape[0], -1) / half for p in parts]
    flat.append((state.t / spec.max_steps)[:, None])
    return np.concatenate(flat, axis=1).astype(np.float32)
