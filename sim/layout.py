"""Placing obstacles, landmarks and agents at the start of an episode, batched over environments.

Every sampler draws candidates for all environments at once and repairs only the rows that break
a rule, so a reset of many environments costs a few array operations, not a loop over them.
"""

from __future__ import annotations

import numpy as np

from sim.spec import ScenarioSpec, SpecError

_TRIES = 64  # candidates drawn per environment and round
_ROUNDS = 50


_OBSTACLE_TRIES = 200


def obstacles(spec: ScenarioSpec) -> np.ndarray:
    """The fixed obstacles of a scenario, (L, 2), a function of the layout seed alone.

    For formation control they are placed so that most landmark positions keep the ring clear
    of them (docs/scenarios.md, "Formation control (paper 5.1)": never on the ring); the landmark sampler enforces it per episode.
    Candidates are scored in blocks of 1, 2, 4, ... (formation-15: 21 ms one at a time, 5 ms in
    blocks); the blocks do not change the layout chosen (`place_obstacles`).
    """
    sizes: list[int] = []
    left = _OBSTACLE_TRIES
    while left:
        sizes.append(min(2 ** len(sizes), left))
        left -= sizes[-1]
    return place_obstacles(spec, sizes)


def place_obstacles(spec: ScenarioSpec, blocks: list[int]) -> np.ndarray:
    """Up to sum(blocks) candidate layouts, the first that keeps half the probes clear, else the
    first best, drawn and scored a block at a time. Whatever the blocks, the same layout: a (B, L, 2)
    draw is B consecutive (L, 2) draws, and the choice is the one a loop over single candidates
    makes."""
    count = spec.n_obstacles
    assert count is not None  # ScenarioSpec.__post_init__ resolves None to the task's default
    if count == 0:
        return np.zeros((0, 2))
    rng = np.random.default_rng([spec.seed, 0x0B5])
    # Gaps of two agent diameters to walls and between disks, so a push-back out of one disk
    # never lands an agent inside another or behind a wall.
    gap = 4 * spec.agent_radius
    half = spec.map_size / 2 - spec.obstacle_radius - gap
    if half <= 0:
        raise SpecError("n_obstacles", "the map is too small for obstacles")
    probe_rng = np.random.default_rng([spec.seed, 0x9B0BE])
    probes = _landmark_candidates(spec, probe_rng, 1, 256)[0]  # (P, m, 2)
    best, best_ok = None, -1.0
    for size in blocks:
        cand = rng.uniform(-half, half, size=(size, count, 2))
        apart = np.linalg.norm(cand[:, :, None] - cand[:, None], axis=-1) + np.eye(count) * 1e9
        valid = ~(apart < 2 * spec.obstacle_radius + gap).any(axis=(-1, -2))
        if not valid.any():
            continue
        ok = np.full(len(cand), -1.0)
        ok[valid] = _landmarks_clear(spec, probes[None], cand[valid][:, None]).mean(axis=-1)
        top = int(ok.argmax())  # the first of equal scores, as a strict > over rounds keeps
        if ok[top] > best_ok:
            best, best_ok = cand[top], float(ok[top])
        enough = np.flatnonzero(ok >= 0.5)
        if len(enough):
            best, best_ok = cand[enough[0]], float(ok[enough[0]])
            break
    if best is None or best_ok <= 0.05:
        raise SpecError(
            "n_obstacles", f"cannot place {count} obstacles that keep the rings clear on this map"
        )
    return best


def _landmark_candidates(
    spec: ScenarioSpec, rng: np.random.Generator, count: int, tries: int
) -> np.ndarray:
    """(count, tries, m, 2) landmark centres drawn from the task's placement region."""
    m = spec.n_landmarks
    if spec.kind == "formation":
        lim = spec.map_size / 6
    else:
        lim = spec.map_size / 2 - spec.ring_radius - spec.agent_radius
    return rng.uniform(-lim, lim, size=(count, tries, m, 2))


def _landmarks_clear(spec: ScenarioSpec, cand: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Whether each candidate (..., m, 2) keeps its rings clear of obstacles and of each other."""
    r_ring, r_a, r_o = spec.ring_radius, spec.agent_radius, spec.obstacle_radius
    ok = np.ones(np.broadcast_shapes(cand.shape[:-2], obs.shape[:-2]), dtype=bool)
    if obs.shape[-2]:
        d = np.linalg.norm(cand[..., :, None, :] - obs[..., None, :, :], axis=-1)  # (..., m, L)
        on_ring = np.abs(d - r_ring) < r_o + r_a + 0.05
        body = d < r_o + (r_o + 4 * r_a if spec.embodied_landmarks else r_a)
        ok &= ~(on_ring | body).any(axis=(-1, -2))
    m = cand.shape[-2]
    if m > 1:
        d = np.linalg.norm(cand[..., :, None, :] - cand[..., None, :, :], axis=-1)
        d = d + np.eye(m) * 1e9
        ok &= (d >= 2 * r_ring + 4 * r_a).all(axis=(-1, -2))
    return ok


def landmarks(
    spec: ScenarioSpec, rng: np.random.Generator, obs: np.ndarray, count: int
) -> np.ndarray:
    """(count, m, 2) landmark centres for `count` new episodes."""
    out = np.zeros((count, spec.n_landmarks, 2))
    todo = np.arange(count)
    for _ in range(_ROUNDS):
        cand = _landmark_candidates(spec, rng, len(todo), _TRIES)
        ok = _landmarks_clear(spec, cand, obs[None, None])
        hit = ok.any(axis=1)
        first = ok.argmax(axis=1)
        out[todo[hit]] = cand[hit, first[hit]]
        todo = todo[~hit]
        if not len(todo):
            return out
    # Feasibility was checked when the world was built; a miss here is astronomically rare, so
    # keep the last candidate rather than stall a training loop.
    out[todo] = cand[~hit, 0]
    return out


def agents(
    spec: ScenarioSpec, rng: np.random.Generator, solids: np.ndarray, count: int
) -> np.ndarray:
    """(count, n, 2) non-overlapping starts clear of walls and of the solid disks (count, S, 2)."""
    n, r_a = spec.n_agents, spec.agent_radius
    half = spec.map_size / 2 - r_a
    pos = rng.uniform(-half, half, size=(count, n, 2))
    for _ in range(200):
        bad = _overlapping(spec, pos, solids)
        if not bad.any():
            break
        pos[bad] = rng.uniform(-half, half, size=(int(bad.sum()), 2))
    return pos


def _overlapping(spec: ScenarioSpec, pos: np.ndarray, solids: np.ndarray) -> np.ndarray:
    """(count, n) agents that overlap an earlier agent or a solid; the first of a pair stays."""
    n, r_a = spec.n_agents, spec.agent_radius
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
    earlier = np.tril(np.ones((n, n), dtype=bool), k=-1)
    bad = ((d < 2 * r_a + 1e-3) & earlier).any(axis=-1)
    if solids.shape[1]:
        ds = np.linalg.norm(pos[:, :, None] - solids[:, None], axis=-1)
        bad |= (ds < spec.obstacle_radius + r_a + 1e-3).any(axis=-1)
    return bad


def check_feasible(spec: ScenarioSpec) -> None:
    """Raise SpecError when the landmarks of this scenario can rarely be placed."""
    obs = obstacles(spec)
    rng = np.random.default_rng([spec.seed, 0xFEA5])
    cand = _landmark_candidates(spec, rng, 1, 512)
    rate = _landmarks_clear(spec, cand, obs[None, None]).mean()
    if rate < 0.002:
        field = "n_landmarks" if spec.kind == "containment" else "n_obstacles"
        raise SpecError(
            field,
            f"{spec.n_landmarks} landmark(s) with rings of {spec.ring_radius:.2f} m do not fit "
            f"on a {spec.map_size:g} m map with {spec.n_obstacles} obstacle(s)",
        )
