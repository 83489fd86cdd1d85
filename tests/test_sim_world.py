"""The batched world by its properties: shapes, determinism, invariants of moves and rewards."""

from __future__ import annotations

import numpy as np
import pytest

from sim import PRESETS, World, preset
from sim.observation import GRID, N_CHANNELS, N_VECTOR, observe
from sim.spec import ScenarioSpec, SpecError
from sim.state import State
from sim.world import move


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_steps_with_fixed_observation_shapes(name: str) -> None:
    spec = preset(name)
    world = World(spec, 3, seed=1)
    obs = world.observe()
    n = spec.n_agents
    assert obs.grid.shape == (3, n, N_CHANNELS, GRID, GRID) and obs.grid.dtype == np.float32
    assert obs.vec.shape == (3, n, N_VECTOR) and obs.adj.shape == (3, n, n)
    assert obs.adj[:, np.arange(n), np.arange(n)].all()
    assert 0.0 <= obs.grid.min() and obs.grid.max() <= 1.0
    out = world.step(np.random.default_rng(0).integers(0, 5, (3, n)))
    assert out.reward.shape == (3, n) and np.isfinite(out.reward).all()


def test_same_seed_same_trajectory_bit_for_bit() -> None:
    spec = preset("containment-8")
    runs = []
    for _ in range(2):
        world = World(spec, 4, seed=7)
        rng = np.random.default_rng(3)
        trace = []
        for _ in range(200):  # crosses episode ends, so auto-reset is covered
            out = world.step(rng.integers(0, 5, (4, spec.n_agents)))
            trace.append((world.state.pos.copy(), out.reward.copy(), out.done.copy()))
        runs.append(trace)
    for (p1, r1, d1), (p2, r2, d2) in zip(*runs):
        assert np.array_equal(p1, p2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)


def test_the_observation_after_a_step_equals_one_computed_from_the_state_alone() -> None:
    # step hands the reward's matching to observe and re-matches only the rows that auto-reset;
    # the observation must be the one observe computes from scratch, auto-resets included.
    spec = preset("containment-8")
    world = World(spec, 6, seed=5)
    rng = np.random.default_rng(1)
    resets = 0
    for _ in range(120):
        out = world.step(rng.integers(0, 5, (6, spec.n_agents)))
        resets += int(out.done.sum())
        fresh = observe(spec, world.state)
        assert all(np.array_equal(a, b) for a, b in zip(out.obs, fresh))
    assert resets > 0


def test_moves_are_first_order_and_walls_clip() -> None:
    spec = preset("formation-5", n_obstacles=0)
    world = World(spec, 1, seed=0)
    start = world.state.pos.copy()
    world.step(np.full((1, 5), 1))
    assert np.allclose(
        world.state.pos[..., 0] - start[..., 0], np.minimum(0.1, 1.4 - start[..., 0])
    )
    for _ in range(40):
        world.step(np.full((1, 5), 1))
    assert np.allclose(world.state.pos[..., 0], spec.map_size / 2 - spec.agent_radius)


def test_obstacles_are_impenetrable() -> None:
    spec = preset("formation-15")
    world = World(spec, 8, seed=2)
    rng = np.random.default_rng(0)
    reach = spec.obstacle_radius + spec.agent_radius
    for _ in range(150):
        world.step(rng.integers(0, 5, (8, spec.n_agents)))
        d = np.linalg.norm(world.state.pos[:, :, None] - world.state.obstacles[:, None], axis=-1)
        assert (d >= reach - 1e-9).all()


def test_a_move_onto_a_centre_or_into_a_squeeze_stays_put() -> None:
    """The push has no direction at a disk's centre, and two disks can push an agent into a
    third; both once let hypothesis find an agent inside a solid (containment-10, speed 2)."""
    spec = preset("formation-5", n_obstacles=3, obstacle_radius=0.15, agent_radius=0.05, speed=2.0)
    reach = spec.obstacle_radius + spec.agent_radius  # 0.2, one step at speed 2
    start = np.array([[[1.0, 0.0], [0.0, 0.5], [-1.0, -1.0], [-1.2, -1.0], [1.2, 1.2]]])
    # Disk 0 sits one step right of agent 0; disks 1 and 2 touch each other, and agent 1
    # steps down into the gap between them.
    obstacles = np.array([[[1.2, 0.0], [-0.15, 0.3], [0.15, 0.3]]])
    state = State(
        start, np.zeros((1, 5, 2)), obstacles, np.zeros(1, int), np.zeros((1, 5), np.int8)
    )
    pos, touching = move(spec, state, np.array([[1, 4, 0, 0, 0]]))
    assert np.array_equal(pos[0, :2], start[0, :2]) and touching[0, :2].all()
    d = np.linalg.norm(pos[:, :, None] - obstacles[:, None], axis=-1)
    assert (d >= reach - 1e-9).all()


def test_reward_is_own_distance_minus_own_collision() -> None:
    spec = preset("containment-14")
    world = World(spec, 16, seed=5)
    rng = np.random.default_rng(1)
    for _ in range(30):
        out = world.step(rng.integers(0, 5, (16, spec.n_agents)))
        own = -np.minimum(out.distance, spec.distance_clip) - spec.collision_penalty * out.collided
        assert np.allclose(out.reward, own, atol=1e-6)
        team = -np.minimum(out.distance, spec.distance_clip).mean(
            axis=1
        ) - spec.collision_penalty * out.collided.mean(axis=1)
        assert np.allclose(out.team_reward, team, atol=1e-6)
        assert (out.reward >= -spec.distance_clip - spec.collision_penalty - 1e-6).all()


def test_own_and_team_reward_by_hand() -> None:
    """Two agents on a formation ring of 0.5 m around the origin, its anchor at angle 0: agent 0
    sits on slot (0.5, 0), agent 1 is 0.3 m short of slot (-0.5, 0) and touches nothing."""
    from sim.world import outcome

    spec = preset("formation-5", n_agents=2, n_obstacles=0)
    pos = np.array([[[0.5, 0.0], [-0.2, 0.0]]])
    slot_pos = np.array([[[0.5, 0.0], [-0.5, 0.0]]])
    collided = np.array([[False, True]])  # as if agent 1 touched a body: its own penalty only
    reward, success, dist = outcome(spec, pos, slot_pos, collided)
    assert np.allclose(dist, [[0.0, 0.3]])
    assert np.allclose(reward, [[-0.0, -0.3 - 0.5]])
    assert np.isclose(reward.mean(), -(0.0 + 0.3) / 2 - 0.5 * (0 + 1) / 2)
    assert not success[0]


def test_success_when_every_agent_sits_on_its_slot() -> None:
    from sim.assignment import slots

    spec = preset("formation-5", n_obstacles=0)
    world = World(spec, 1, seed=0, auto_reset=False)
    s = slots(spec, world.state.pos, world.state.landmarks)
    world.state = world.state._replace(pos=s.copy())
    out = world.step(np.zeros((1, 5), dtype=int))
    assert out.terminated.all() and not out.truncated.any()
    assert out.distance.max() < 1e-9


def test_episode_cap_truncates() -> None:
    spec = preset("formation-5", max_steps=5)
    world = World(spec, 2, seed=0)
    for _ in range(5):
        out = world.step(np.zeros((2, 5), dtype=int))
    assert out.truncated.all() and (world.state.t == 0).all()  # reset after the cap
    assert (out.final_state.t == 5).all()


def test_spec_limits() -> None:
    with pytest.raises(SpecError, match="whole number"):
        ScenarioSpec(kind="containment", n_agents=9, n_landmarks=2)
    with pytest.raises(SpecError, match="map_size"):
        ScenarioSpec(map_size=0.5)
    with pytest.raises(SpecError, match="finite"):
        ScenarioSpec(dt=float("nan"))


def test_observations_still_held_are_never_overwritten() -> None:
    """The world refills the arrays of observations nobody holds; anything held must stay put."""
    import torch

    spec = preset("formation-5")
    world = World(spec, 6, seed=4)
    rng = np.random.default_rng(0)
    held = []
    for t in range(12):
        out = world.step(rng.integers(0, 5, (6, 5)))
        kind = t % 4
        if kind == 0:
            keep = out  # the Step
        elif kind == 1:
            keep = out.obs.grid[2]  # a view
        elif kind == 2:
            keep = torch.from_numpy(out.obs.vec)  # a tensor sharing the memory
        else:
            keep = None  # dropped: its arrays may be reused
        if keep is not None:
            snapshot = out.obs.grid.copy() if kind != 2 else out.obs.vec.copy()
            held.append((kind, keep, snapshot))
        del out
    for kind, keep, snapshot in held:
        now = {0: lambda k: k.obs.grid, 1: lambda k: k, 2: lambda k: k.numpy()}[kind](keep)
        expected = snapshot[2] if kind == 1 else snapshot
        assert np.array_equal(now, expected)
