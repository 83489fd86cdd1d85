"""sim.diagnosis on episodes whose failure is known by construction, and on the scripted
controller's real failures (no torch: the reading of recordings alone)."""

from __future__ import annotations

import numpy as np

from sim import preset
from sim.assignment import match, slots
from sim.diagnosis import diagnose, summary
from sim.evaluation import Recording, SlotPolicy, evaluate, validation_seeds
from sim.world import World


def _at_slots(spec, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions with every agent exactly on its matched slot (the anchors stay put), plus the
    episode's landmarks and obstacles."""
    world = World(spec, 1, seed=0, auto_reset=False)
    world.reset([seed])
    st = world.state
    s = slots(spec, st.pos, st.landmarks)
    _, col = match(st.pos, s)
    return s[0][col[0]], st.landmarks[0], st.obstacles[0]


def _recording(
    spec, pos: np.ndarray, landmarks: np.ndarray, obstacles: np.ndarray, actions: np.ndarray
) -> Recording:
    return Recording(
        spec=spec,
        pos=pos,
        landmarks=landmarks,
        obstacles=obstacles,
        slots=slots(spec, pos[-1:], landmarks[None])[0],
        actions=actions,
        success=False,
    )


def test_an_agent_one_move_off_its_slot_is_a_near_miss_that_one_move_solves() -> None:
    spec = preset("containment-8")
    home, lm, obs = _at_slots(spec, 1_000_000_000)
    assert match(home[None], slots(spec, home[None], lm[None]))[0].max() < 1e-9
    rel = home - lm[np.linalg.norm(home[:, None] - lm[None], axis=-1).argmin(axis=1)]

    def stepped_out(i: int) -> np.ndarray:
        out = home.copy()
        out[i, 1] += 0.15 * np.sign(rel[i, 1])  # outward along y: away from the body
        return out

    # An agent that is not an anchor: stepping out leaves every slot where it was.
    agent = next(
        i
        for i in range(spec.n_agents)
        if abs(rel[i, 1]) > 0.2
        and np.allclose(
            slots(spec, stepped_out(i)[None], lm[None]), slots(spec, home[None], lm[None])
        )
    )
    off = stepped_out(agent)
    pos = np.stack([home, off, off])  # it stepped out and stood there
    actions = np.zeros((2, spec.n_agents), dtype=np.int8)
    actions[0, agent] = 3 if rel[agent, 1] > 0 else 4
    (f,) = diagnose(spec, [_recording(spec, pos, lm, obs, actions)])
    assert f.kind == "near_miss" and f.worst_agent == agent and abs(f.worst_distance - 0.15) < 0.02
    assert f.inside_at_end == spec.n_agents - 1 and f.most_inside == spec.n_agents
    assert f.one_move_succeeds and f.worst_still == 0.5 and f.anchor_moves == 0


def test_an_agent_far_off_and_walking_into_a_wall_is_stuck() -> None:
    spec = preset("containment-8")
    home, lm, obs = _at_slots(spec, 1_000_000_001)
    edge = spec.map_size / 2 - spec.agent_radius
    far = int(np.argmin(home[:, 0]))  # the westmost agent, pressed against the east wall
    pos = np.repeat(home[None], 4, axis=0)
    pos[:, far] = [edge, home[far, 1]]
    actions = np.zeros((3, spec.n_agents), dtype=np.int8)
    actions[:, far] = 1  # east, every step
    (f,) = diagnose(spec, [_recording(spec, pos, lm, obs, actions)])
    assert f.worst_agent == far and f.worst_distance >= 0.3
    assert (
        f.kind == "stuck"
        and f.worst_blocked == 1.0
        and f.worst_net_move == 0
        and not f.one_move_succeeds
    )


def test_every_failure_of_the_scripted_controller_is_read() -> None:
    spec = preset("containment-8")
    result, recordings = evaluate(SlotPolicy(spec), spec, 30, validation_seeds(30), record=30)
    failures = diagnose(spec, recordings)
    assert [f.episode for f in failures] == [e for e, ok in enumerate(result.success) if not ok]
    total = summary(failures, 30)
    assert total["failed"] == total["near_miss"] + total["stuck"] + total["lost"] == len(failures)
    for f in failures:
        assert 0 <= f.inside_at_end <= f.most_inside < spec.n_agents
        assert f.kind in ("near_miss", "stuck", "lost") and (f.kind == "near_miss") == (
            f.worst_distance < 0.3
        )
