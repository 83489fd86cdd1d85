"""The compiled simulator against a plain NumPy/scipy reference kept here, on random states.

The reference is the simulator as first written (before sim/kernels.py): obvious array code that
is easy to check against docs/scenarios.md by eye. Observations must agree to 1e-6 (the grid sums
bilinear weights in another order), everything discrete and every position exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from sim import World, preset
from sim.assignment import match, slots
from sim.observation import COARSE, GRID, N_CHANNELS, N_VECTOR, Obs, fine_cell, observe
from sim.spec import ScenarioSpec
from sim.state import ACTION_VECTORS, State, solids

_C = (GRID - 1) / 2
_OFFS = np.arange(GRID) - _C


def ref_splat(out: np.ndarray, ch: int, rel: np.ndarray, keep: np.ndarray, cell: float) -> None:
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
            w = (frac[..., 0] if dx else 1 - frac[..., 0]) * (
                frac[..., 1] if dy else 1 - frac[..., 1]
            )
            ok = keep & (x >= 0) & (x < GRID) & (y >= 0) & (y < GRID)
            idx = base[ok] + y[ok] * GRID + x[ok]
            flat += np.bincount(idx, weights=w[ok], minlength=flat.size).astype(np.float32)


def ref_observe(spec: ScenarioSpec, state: State, slot_pos: np.ndarray | None = None) -> Obs:
    pos, lm = state.pos, state.landmarks
    batch, n = pos.shape[:2]
    if slot_pos is None:
        slot_pos = slots(spec, pos, lm)
    fine = fine_cell(spec)
    coarse = fine * COARSE
    det2 = spec.detection_radius**2
    grid = np.zeros((batch, n, N_CHANNELS, GRID, GRID), dtype=np.float32)

    rel_a = pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, j, 2): j seen from i
    d2_a = np.einsum("bijd,bijd->bij", rel_a, rel_a)
    others = ~np.eye(n, dtype=bool)
    ref_splat(grid, 0, rel_a, (d2_a <= det2) & others, fine)

    rel_s = slot_pos[:, None, :, :] - pos[:, :, None, :]  # (B, i, slot, 2)
    d2_s = np.einsum("bisd,bisd->bis", rel_s, rel_s)
    ref_splat(grid, 3, rel_s, d2_s <= det2, fine)
    ref_splat(grid, 5, rel_s, np.ones_like(d2_s, dtype=bool), coarse)
    rel_l = lm[:, None, :, :] - pos[:, :, None, :]  # (B, i, m, 2)
    ref_splat(grid, 4, rel_l, np.ones(rel_l.shape[:3], dtype=bool), coarse)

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
        seen = (
            np.sqrt(np.einsum("bnsd,bnsd->bns", rel_o, rel_o))
            <= spec.detection_radius + spec.obstacle_radius
        )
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
    walls = np.stack(
        [half - pos[..., 0], half + pos[..., 0], half - pos[..., 1], half + pos[..., 1]], -1
    )
    vec[..., 8:12] = (
        np.minimum(walls - spec.agent_radius, spec.detection_radius) / spec.detection_radius
    )
    vec[..., 12] = (state.t / spec.max_steps)[:, None]
    adj = d2_a <= spec.communication_radius**2
    vec[..., 13] = (adj.sum(axis=2) - 1) / 10.0
    # The slot scipy's assignment gives each agent (ties aside, the kernel's Hungarian agrees).
    _, col = ref_match(pos, slot_pos)
    vec[..., 14:16] = np.take_along_axis(rel_s, col[:, :, None, None], axis=2)[:, :, 0]
    return Obs(grid=grid, vec=vec, adj=adj)


def ref_match(pos: np.ndarray, slot_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    diff = pos[:, :, None, :] - slot_pos[:, None, :, :]
    cost = np.sqrt(np.einsum("bijd,bijd->bij", diff, diff))
    col = np.stack([linear_sum_assignment(c)[1] for c in cost])
    return np.take_along_axis(cost, col[:, :, None], axis=2)[:, :, 0], col


def ref_contacts(spec: ScenarioSpec, pos: np.ndarray) -> np.ndarray:
    rel = pos[:, :, None, :] - pos[:, None, :, :]
    d2 = np.einsum("bijd,bijd->bij", rel, rel)
    n = pos.shape[1]
    d2[:, np.arange(n), np.arange(n)] = np.inf
    return (d2 < (2 * spec.agent_radius) ** 2).any(axis=2)


def ref_move(
    spec: ScenarioSpec, state: State, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """First-order update; walls clip, solids push back to their surface.

    Returns (new positions, touching a solid (B, n)).
    """
    step = ACTION_VECTORS[actions] * (spec.speed * spec.dt)
    lim = spec.map_size / 2 - spec.agent_radius
    pos = np.clip(state.pos + step, -lim, lim)
    disks = solids(spec, state)
    touching = np.zeros(pos.shape[:2], dtype=bool)
    if disks.shape[1]:
        reach = spec.obstacle_radius + spec.agent_radius
        rel = pos[:, :, None, :] - disks[:, None, :, :]  # (B, n, S, 2)
        dist = np.sqrt(np.einsum("bnsd,bnsd->bns", rel, rel))
        inside = dist < reach
        safe = np.maximum(dist, 1e-9)[..., None]
        push = np.where(inside[..., None], rel / safe * (reach - dist)[..., None], 0.0)
        pos = np.clip(pos + push.sum(axis=2), -lim, lim)
        # Where the push fails (a landing on a centre, a squeeze between disks), stay put.
        after = np.linalg.norm(pos[:, :, None, :] - disks[:, None, :, :], axis=-1)
        stuck = (after < reach - 1e-9).any(axis=2)
        pos = np.where(stuck[..., None], state.pos, pos)
        # Touching: inside before the push, or resting on the surface.
        touching = (dist < reach + 1e-6).any(axis=2)
    return pos, touching


def ref_step(spec: ScenarioSpec, state: State, actions: np.ndarray) -> dict[str, np.ndarray]:
    """One step by docs/scenarios.md, without auto-reset."""
    pos, touching = ref_move(spec, state, actions)
    collided = touching | ref_contacts(spec, pos)
    dist, _ = ref_match(pos, slots(spec, pos, state.landmarks))
    # Each agent's own matched distance and own collision (docs/scenarios.md, revised 2026-12-16).
    reward = (-np.minimum(dist, spec.distance_clip) - spec.collision_penalty * collided).astype(
        np.float32
    )
    success = (dist < spec.success_threshold).all(axis=1) & ~collided.any(axis=1)
    return {
        "pos": pos,
        "reward": reward,
        "collided": collided,
        "distance": dist,
        "terminated": success,
    }


SPECS = [
    preset("formation-5"),
    preset("formation-15-6m"),
    preset("containment-8"),
    preset("containment-14"),
    # Other radii and cells: a big detection range, fat obstacles, a containment with obstacles.
    preset("containment-10-6m", n_obstacles=3, detection_radius=1.7, obstacle_radius=0.35),
    preset("formation-10", detection_radius=0.45, communication_radius=0.6, agent_radius=0.05),
]


def random_state(spec: ScenarioSpec, batch: int, rng: np.random.Generator) -> State:
    """States of a world run for a while, then some agents thrown anywhere (walls and solids
    included): the observation is defined for every position, not only for reachable ones."""
    world = World(spec, batch, seed=int(rng.integers(1 << 30)))
    for _ in range(int(rng.integers(0, 12))):
        world.step(rng.integers(0, 5, (batch, spec.n_agents)))
    s = world.state
    half = spec.map_size / 2
    pos = s.pos.copy()
    thrown = rng.random(pos.shape[:2]) < 0.3
    pos[thrown] = rng.uniform(-half, half, (int(thrown.sum()), 2))
    t = rng.integers(0, spec.max_steps, batch).astype(np.int32)
    return s._replace(pos=pos, t=t, last_action=rng.integers(0, 5, pos.shape[:2]).astype(np.int8))


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.kind}-{s.n_agents}-{s.map_size:g}m")
def test_observation_equals_reference(spec: ScenarioSpec) -> None:
    rng = np.random.default_rng(spec.n_agents)
    state = random_state(spec, 24, rng)
    s = slots(spec, state.pos, state.landmarks)
    ours, ref = observe(spec, state, s), ref_observe(spec, state, s)
    assert ours.grid.shape == ref.grid.shape and ours.grid.dtype == np.float32
    np.testing.assert_allclose(ours.grid, ref.grid, rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours.vec, ref.vec, rtol=0, atol=1e-6)
    assert np.array_equal(ours.adj, ref.adj)
    assert ref.grid.any(axis=(0, 1, 3, 4)).all(), "every channel is exercised"
    # Without precomputed slots the same observation comes out, and refilling old arrays
    # (what the world does with observations nobody holds) leaves nothing of their contents.
    assert np.array_equal(observe(spec, state).grid, ours.grid)
    stale = Obs(np.full_like(ours.grid, np.nan), np.full_like(ours.vec, np.nan), ~ours.adj)
    refilled = observe(spec, state, s, out=stale)
    assert refilled is stale
    assert all(np.array_equal(a, b) for a, b in zip(refilled, ours))


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.kind}-{s.n_agents}-{s.map_size:g}m")
def test_step_equals_reference(spec: ScenarioSpec) -> None:
    rng = np.random.default_rng(1000 + spec.n_agents)
    world = World(spec, 32, seed=3, auto_reset=False)
    disks = solids(spec, world.state)
    if disks.shape[1]:
        # Some agents start against a disk or a wall, so that pushes and clips happen.
        pos = world.state.pos.copy()
        which = rng.integers(0, disks.shape[1], 32)
        angle = rng.uniform(0, 2 * np.pi, 32)
        reach = spec.obstacle_radius + spec.agent_radius + rng.uniform(0, 0.08, 32)
        pos[:, 0] = disks[np.arange(32), which] + reach[:, None] * np.stack(
            [np.cos(angle), np.sin(angle)], -1
        )
        pos[:, 1, 0] = spec.map_size / 2 - spec.agent_radius - rng.uniform(0, 0.05, 32)
        world.state = world.state._replace(pos=pos)
    for _ in range(15):
        actions = rng.integers(0, 5, (32, spec.n_agents))
        expected = ref_step(spec, world.state, actions)
        out = world.step(actions)
        assert np.array_equal(world.state.pos, expected["pos"])
        assert np.array_equal(out.reward, expected["reward"])
        assert np.array_equal(out.collided, expected["collided"])
        assert np.array_equal(out.distance, expected["distance"])
        assert np.array_equal(out.terminated, expected["terminated"])


@pytest.mark.parametrize("n", [1, 2, 5, 15, 50])
def test_assignment_is_scipys_even_with_ties(n: int) -> None:
    rng = np.random.default_rng(n)
    pos = rng.uniform(-1.5, 1.5, (40, n, 2))
    slot_pos = rng.uniform(-1.5, 1.5, (40, n, 2))
    # A quarter on a coarse lattice, so that many assignments tie exactly; a quarter settled a
    # few cm from a shuffle of the slots, where the nearest slots already are the optimum.
    pos[20:30] = np.round(pos[20:30])
    slot_pos[20:30] = np.round(slot_pos[20:30])
    pos[30:] = slot_pos[30:, rng.permutation(n)] + rng.normal(0, 0.02, pos[30:].shape)
    dist, col = match(pos, slot_pos)
    ref_dist, ref_col = ref_match(pos, slot_pos)
    assert np.array_equal(col, ref_col) and np.array_equal(dist, ref_dist)
