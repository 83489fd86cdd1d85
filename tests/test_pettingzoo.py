"""The PettingZoo adapter through PettingZoo's own test suite, plus a multi-step determinism
check of our own (parallel_seed_test compares only the first step)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test
from pettingzoo.utils.conversions import parallel_to_aec

from sim.pettingzoo_env import parallel_env

# A short cap keeps the suite's runtime modest.
SMALL = dict(max_steps=25)


@pytest.mark.parametrize("preset", ["formation-5", "containment-8"])
def test_parallel_api(preset: str) -> None:
    env = parallel_env(preset, **SMALL)
    parallel_api_test(env, num_cycles=100)
    assert env.max_cycles == 100  # set by the test, and not read by us: episodes keep our cap


def test_aec_api_and_seeds() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Observation is not a NumPy array": ours is a Dict
        api_test(parallel_to_aec(parallel_env("formation-5", **SMALL)), num_cycles=60)
    seed_test(lambda: parallel_to_aec(parallel_env("containment-8", **SMALL)), num_cycles=60)
    parallel_seed_test(lambda: parallel_env("formation-5", **SMALL), num_cycles=60)


def rollout(env, seed: int, episodes: int) -> list:
    """Observations, rewards and ends of several whole episodes under seeded random actions."""
    trace = []
    env.reset(seed=seed)
    for i, agent in enumerate(env.possible_agents):
        env.action_space(agent).seed(seed + i)
    for episode in range(episodes):
        if episode:
            env.reset()  # unseeded: continues from the first seed
        while env.agents:
            actions = {a: env.action_space(a).sample() for a in env.agents}
            obs, rew, term, trunc, _ = env.step(actions)
            trace.append((obs, rew, term, trunc, env.state()))
    return trace


def test_many_steps_and_episodes_are_deterministic() -> None:
    make = lambda: parallel_env("containment-8", **SMALL)  # noqa: E731
    a, b = rollout(make(), 7, 3), rollout(make(), 7, 3)
    assert len(a) == len(b) >= 3
    assert all(data_equivalence(x, y) for x, y in zip(a, b))
    c = rollout(make(), 8, 3)
    assert not all(data_equivalence(x[0], y[0]) for x, y in zip(a, c))


def test_spaces_hold_the_observations_and_state() -> None:
    env = parallel_env("formation-15-6m", render_mode="rgb_array", detection_radius=1.0)
    obs, infos = env.reset(seed=3)
    assert env.spec.map_size == 6.0 and env.spec.detection_radius == 1.0
    for agent in env.agents:
        assert env.observation_space(agent).contains(obs[agent])
        assert obs[agent]["adj"][env.possible_agents.index(agent)] == 1  # itself
    assert env.state_space.contains(env.state())
    obs, rew, _, _, infos = env.step({a: 1 for a in env.agents})
    for agent in env.possible_agents:  # each agent's own reward: its matched distance and collision
        own = (
            -min(infos[agent]["distance"], env.spec.distance_clip)
            - env.spec.collision_penalty * infos[agent]["collided"]
        )
        assert np.isclose(rew[agent], own, atol=1e-6)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape[2] == 3
