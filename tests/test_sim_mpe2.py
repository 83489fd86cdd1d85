"""Our formation reward and success against mpe2's `simple_formation_v1` (TRANSFER's task, ported).

With TRANSFER's parameters (ring 0.5 m, success below 0.05 m, no obstacles) the two worlds must
agree on every state: same ring anchor (smallest angle around the landmark), same Hungarian
match, same clipped mean (our team reward, the mean of the agents' own rewards, against mpe2's
shared reward). mpe2 has no collision term in its reward, so ours is compared with
collision_penalty = 0; its success ignores collisions while ours requires none, so ours must
equal "mpe2 says done and no agent collides".
"""

from __future__ import annotations

import numpy as np
import pytest
from mpe2.simple_formation.simple_formation import Scenario

from sim import preset
from sim.assignment import slots
from sim.world import agent_contacts, outcome


def transfer_spec(n: int):
    # R_k = max(0.5, 2 r_agent, 3 k r_agent / 2 pi) stays TRANSFER's 0.5 m up to n = 10.
    spec = preset(
        "formation-5", n_agents=n, n_obstacles=0, success_threshold=0.05, collision_penalty=0.0
    )
    assert spec.ring_radius == Scenario.TARGET_RADIUS
    return spec


def mpe2_outcome(n: int, pos: np.ndarray, landmark: np.ndarray) -> tuple[float, bool]:
    scenario = Scenario(terminate_on_success=True)
    world = scenario.make_world(n)
    scenario.reset_world(world, np.random.default_rng(0))
    for agent, p in zip(world.agents, pos):
        agent.state.p_pos = p.copy()
    world.landmarks[0].state.p_pos = landmark.copy()
    return scenario.global_reward(world), scenario.is_terminal(world)


@pytest.mark.parametrize("n", [2, 4, 5, 10])
def test_formation_reward_and_success_agree_with_mpe2(n: int) -> None:
    spec = transfer_spec(n)
    rng = np.random.default_rng(n)
    batch = 40
    landmark = rng.uniform(-0.5, 0.5, (batch, 1, 2))
    pos = rng.uniform(-1.4, 1.4, (batch, n, 2))
    # Half the states near a formation, a few cm off their slots, so both outcomes of success
    # (and the clip at 2 m, for the far ones) are exercised.
    near = slots(spec, pos, landmark)[batch // 2 :]
    pos[batch // 2 :] = near[:, rng.permutation(n)] + rng.normal(0, 0.025, near.shape)
    slot_pos = slots(spec, pos, landmark)
    collided = agent_contacts(spec, pos)
    reward, success, _ = outcome(spec, pos, slot_pos, collided)
    successes = 0
    for b in range(batch):
        ref_reward, ref_done = mpe2_outcome(n, pos[b], landmark[b, 0])
        np.testing.assert_allclose(reward[b].mean(), ref_reward, rtol=0, atol=1e-6)
        assert success[b] == (ref_done and not collided[b].any())
        successes += bool(success[b])
    assert 0 < successes < batch // 2
