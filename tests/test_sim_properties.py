"""Properties of the world over generated scenarios: walls and solids hold, starts follow the
rules of docs/scenarios.md, an episode depends on its own seed alone, snapshots resume exactly."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim import World, preset
from sim.spec import ScenarioSpec, SpecError
from sim.state import solids

SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def scenarios(draw) -> ScenarioSpec:
    name = draw(
        st.sampled_from(
            [
                "formation-5",
                "formation-10",
                "formation-15",
                "containment-8",
                "containment-10",
                "containment-14",
            ]
        )
    )
    big = draw(st.booleans())
    overrides = dict(
        map_size=6.0 if big else 3.0,
        seed=draw(st.integers(0, 1000)),
        agent_radius=draw(st.sampled_from([0.05, 0.1])),
        obstacle_radius=draw(st.sampled_from([0.15, 0.2, 0.3])),
        speed=draw(st.sampled_from([0.5, 1.0, 2.0])),
    )
    if name.startswith("containment"):
        overrides["n_obstacles"] = draw(st.integers(0, 2)) if big else 0
    try:
        spec = preset(name, **overrides)
        World(spec, 1, seed=0)  # feasibility is checked when a world is built
    except SpecError:
        return preset(name)
    return spec


def _solid_clearance(spec: ScenarioSpec, state) -> np.ndarray:
    disks = solids(spec, state)
    if not disks.shape[1]:
        return np.full(state.pos.shape[:2], np.inf)
    d = np.linalg.norm(state.pos[:, :, None] - disks[:, None], axis=-1)
    return (d - spec.obstacle_radius - spec.agent_radius).min(axis=2)


@SETTINGS
@given(spec=scenarios(), seed=st.integers(0, 2**20))
def test_walls_and_solids_hold_whatever_the_actions(spec: ScenarioSpec, seed: int) -> None:
    world = World(spec, 8, seed=seed)
    rng = np.random.default_rng(seed)
    lim = spec.map_size / 2 - spec.agent_radius
    for _ in range(60):
        # Runs of one action push agents into walls and solids, not just around them.
        actions = np.repeat(rng.integers(0, 5, (8, 1)), spec.n_agents, axis=1)
        actions[rng.random(actions.shape) < 0.3] = rng.integers(0, 5)
        world.step(actions)
        assert (np.abs(world.state.pos) <= lim + 1e-12).all()
        assert (_solid_clearance(spec, world.state) >= -1e-9).all()


@SETTINGS
@given(spec=scenarios(), seed=st.integers(0, 2**20))
def test_starts_follow_the_placement_rules(spec: ScenarioSpec, seed: int) -> None:
    world = World(spec, 16, seed=seed)
    s = world.state
    n, r_a, half = spec.n_agents, spec.agent_radius, spec.map_size / 2
    d = np.linalg.norm(s.pos[:, :, None] - s.pos[:, None], axis=-1) + np.eye(n) * 1e9
    assert (d >= 2 * r_a).all(), "agents start apart"
    assert (np.abs(s.pos) <= half - r_a).all() and (_solid_clearance(spec, s) > 0).all()
    assert (s.t == 0).all()
    if spec.kind == "formation":
        assert (np.abs(s.landmarks) <= spec.map_size / 6).all()
    else:
        m = spec.n_landmarks
        apart = (
            np.linalg.norm(s.landmarks[:, :, None] - s.landmarks[:, None], axis=-1)
            + np.eye(m) * 1e9
        )
        assert (apart >= 2 * spec.ring_radius + 4 * r_a - 1e-9).all()
        assert (np.abs(s.landmarks) <= half - spec.ring_radius - r_a + 1e-9).all()
    # Obstacles are the scenario's (its layout seed), the same in every episode.
    assert (s.obstacles == s.obstacles[:1]).all()


@SETTINGS
@given(
    seeds=st.lists(st.integers(0, 2**31 - 1), min_size=1, max_size=6, unique=True),
    other=st.integers(0, 2**31 - 1),
)
def test_an_episode_depends_on_its_own_seed_alone(seeds: list[int], other: int) -> None:
    spec = preset("containment-8")
    alone = World(spec, 1, seed=0)
    batch = World(spec, len(seeds) + 1, seed=123)
    batch.reset([other] + seeds)  # shifted by one, beside an unrelated episode
    for i, s in enumerate(seeds):
        alone.reset([s])
        assert np.array_equal(alone.state.pos[0], batch.state.pos[i + 1])
        assert np.array_equal(alone.state.landmarks[0], batch.state.landmarks[i + 1])


@SETTINGS
@given(spec=scenarios(), seed=st.integers(0, 2**20), split=st.integers(1, 40))
def test_snapshot_resumes_bit_for_bit(spec: ScenarioSpec, seed: int, split: int) -> None:
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 5, (60, 4, spec.n_agents))
    world = World(spec, 4, seed=seed)
    for a in actions[:split]:
        world.step(a)
    snap = world.snapshot()
    first = [world.step(a) for a in actions[split:]]
    world.restore(snap)
    again = [world.step(a) for a in actions[split:]]
    for x, y in zip(first, again):
        assert np.array_equal(x.reward, y.reward) and np.array_equal(x.done, y.done)
        assert np.array_equal(x.obs.grid, y.obs.grid) and np.array_equal(
            x.final_state.pos, y.final_state.pos
        )
