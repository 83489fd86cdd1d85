"""Slots on the landmark rings and the optimal matching of agents to them (docs/scenarios.md,
"Slots and assignment")."""

from __future__ import annotations

import numpy as np

from sim import kernels
from sim.spec import ScenarioSpec

TWO_PI = 2 * np.pi


def slots(spec: ScenarioSpec, pos: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """(B, n, 2) slot positions: k per landmark, landmark-major order.

    Landmark l's ring is anchored at theta_l, the smallest angle around l of the agents whose
    nearest landmark is l (0 where none): for m = 1 this is TRANSFER's rule exactly.
    """
    batch, m, k = pos.shape[0], spec.n_landmarks, spec.k
    rel = pos[:, :, None, :] - landmarks[:, None, :, :]  # (B, n, m, 2)
    angle = np.arctan2(rel[..., 1], rel[..., 0])
    angle = np.where(angle < 0, angle + TWO_PI, angle)  # [0, 2 pi), as mpe2's _find_angle
    if m == 1:
        theta = angle.min(axis=1)  # (B, 1)
    else:
        nearest = np.einsum("bnmd,bnmd->bnm", rel, rel).argmin(axis=2)  # (B, n)
        mine = nearest[:, :, None] == np.arange(m)
        theta = np.where(mine, angle, np.inf).min(axis=1)  # (B, m)
        theta = np.where(np.isinf(theta), 0.0, theta)
    ring = theta[:, :, None] + TWO_PI * np.arange(k) / k  # (B, m, k)
    offs = spec.ring_radius * np.stack([np.cos(ring), np.sin(ring)], axis=-1)
    return (landmarks[:, :, None, :] + offs).reshape(batch, m * k, 2)


def match(pos: np.ndarray, slot_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Optimal assignment of agents to slots by Euclidean distance.

    Returns (distance (B, n), slot index (B, n)). scipy's Hungarian solver is the reference; this
    runs its algorithm, tie-breaking included, compiled over the whole batch, which beats calling
    scipy once per environment (docs/benchmarks.md has both).
    """
    kernel = kernels.match_threads if kernels.threaded(len(pos)) else kernels.match
    return kernel(
        np.ascontiguousarray(pos, dtype=np.float64),
        np.ascontiguousarray(slot_pos, dtype=np.float64),
    )
