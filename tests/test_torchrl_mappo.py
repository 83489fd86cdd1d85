"""TorchRL's own MAPPO parts train on our TorchRL env and are judged by our evaluation protocol
(examples/torchrl_mappo.py, the example docs/guide.md walks through)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("torchrl")

from examples.torchrl_mappo import Config, main, train
from sim import evaluation
from sim.spec import SpecError

# Ten environments of 80-step episodes per batch, and few updates: seconds on two cores.
TINY = Config(
    frames=6_400,
    frames_per_batch=800,
    num_envs=10,
    epochs=4,
    minibatch_size=200,
    hidden=64,
    curve_episodes=0,
)


def test_mappo_trains_on_the_batched_env_and_its_reward_rises() -> None:
    outcome, _ = train(TINY, evaluate_episodes=5)
    assert outcome.frames == TINY.frames and len(outcome.batches) == 8
    assert all(math.isfinite(b["loss"]) for b in outcome.batches)
    rewards = [b["reward"] for b in outcome.batches]
    # Mean per-agent reward of the collected batches: the last two beat the first two.
    assert np.mean(rewards[-2:]) > np.mean(rewards[:2]) + 0.05, rewards
    judged = outcome.evaluation
    assert judged is not None and judged["episodes"] == 5
    assert 0 <= judged["success_rate"] <= 100
    assert 0 < judged["mean_steps"] <= 80


def test_the_trained_actor_acts_on_the_protocols_observations() -> None:
    from sim.spec import preset
    from sim.world import World

    _, greedy = train(
        Config(
            frames=800,
            frames_per_batch=800,
            num_envs=10,
            epochs=1,
            minibatch_size=400,
            hidden=16,
            curve_episodes=0,
        ),
        0,
    )
    world = World(preset("formation-5"), 3, seed=0, auto_reset=False)
    obs = world.reset(evaluation.test_seeds(3))
    actions = greedy.act(obs, world.state)
    assert actions.shape == (3, 5) and actions.dtype == np.int64
    assert ((0 <= actions) & (actions < 5)).all()


def test_the_command_line_refuses_an_unknown_env() -> None:
    with pytest.raises(SpecError, match="formation-5"):
        main(["--env", "cogrl/no-such-v0", "--frames", "800"])
