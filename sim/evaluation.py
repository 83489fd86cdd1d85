"""The evaluation protocol (docs/scenarios.md, "Evaluation protocol"), one function for every algorithm and the service.

E episodes with greedy actions on evaluation seeds disjoint from training seeds, run as one batch
of E environments. Success rate in percent; steps with failures counted at the cap; reward is the
mean per-step reward averaged over agents and episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from sim.observation import Obs
from sim.spec import ScenarioSpec
from sim.state import State
from sim.world import World

# Seed ranges: training draws below 1e9; the service evaluates (and self-learning compares) on
# validation seeds; the benchmarks report on test seeds that nothing is ever tuned on.
TRAIN_SEED_LIMIT = 1_000_000_000
VALIDATION_SEED_BASE = 1_000_000_000
TEST_SEED_BASE = 2_000_000_000


def validation_seeds(episodes: int) -> list[int]:
    return list(range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + episodes))


# The stop rule confirms a target on validation seeds that neither the curve points nor a job's
# evaluation use (both start at the base), so one lucky curve point cannot stop a run.
CONFIRMATION_SEED_OFFSET = 100_000_000


def confirmation_seeds(episodes: int) -> list[int]:
    start = VALIDATION_SEED_BASE + CONFIRMATION_SEED_OFFSET
    return list(range(start, start + episodes))


def test_seeds(episodes: int) -> list[int]:
    return list(range(TEST_SEED_BASE, TEST_SEED_BASE + episodes))


class Policy(Protocol):
    """What evaluation drives. Learned policies read only `obs`; `state` is there for the
    scripted reference controller, which has full information by design."""

    def reset(self, batch_size: int) -> None: ...

    def act(self, obs: Obs, state: State) -> np.ndarray: ...


@dataclass
class EvaluationResult:
    episodes: int
    success_rate: float  # percent of episodes that succeeded
    mean_steps: float  # failures count the episode cap
    mean_reward: float  # per step, averaged over agents, then episodes
    collisions: float  # agent-steps in collision per episode
    final_distance: float  # mean matched distance at the episode's end, metres
    seeds: list[int] = field(default_factory=list)
    success: list[bool] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        return {
            "episodes": self.episodes,
            "success_rate": self.success_rate,
            "mean_steps": self.mean_steps,
            "mean_reward": self.mean_reward,
            "collisions": self.collisions,
            "final_distance": self.final_distance,
        }

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Recording:
    """One episode, step by step: enough to draw its trajectory picture."""

    spec: ScenarioSpec
    pos: np.ndarray  # (T + 1, n, 2)
    landmarks: np.ndarray  # (m, 2)
    obstacles: np.ndarray  # (L, 2)
    slots: np.ndarray  # (n, 2) at the last step
    actions: np.ndarray  # (T, n)
    success: bool


def evaluate(
    policy: Policy,
    spec: ScenarioSpec,
    episodes: int = 30,
    seeds: Sequence[int] | None = None,
    record: int = 0,
) -> tuple[EvaluationResult, list[Recording]]:
    """Run `episodes` episodes of `policy` on `spec`; record the first `record` of them."""
    seeds = list(seeds) if seeds is not None else validation_seeds(episodes)
    if len(seeds) != episodes:
        raise ValueError(f"need {episodes} seeds, got {len(seeds)}")
    world = World(spec, episodes, seed=0, auto_reset=False)
    obs = world.reset(seeds)
    policy.reset(episodes)
    active = np.ones(episodes, dtype=bool)
    steps = np.zeros(episodes, dtype=np.int64)
    ret = np.zeros(episodes)
    collisions = np.zeros(episodes)
    success = np.zeros(episodes, dtype=bool)
    final_d = np.zeros(episodes)
    traj = [world.state.pos[:record].copy()] if record else []
    acts = []
    for _ in range(spec.max_steps):
        actions = np.asarray(policy.act(obs, world.state))
        out = world.step(actions)
        obs = out.obs
        ret += np.where(active, out.team_reward, 0.0)
        collisions += np.where(active, out.collided.sum(axis=1), 0)
        steps += active
        final_d = np.where(active, out.distance.mean(axis=1), final_d)
        success |= active & out.terminated
        if record:
            traj.append(world.state.pos[:record].copy())
            acts.append(actions[:record].copy())
        active &= ~out.done
        if not active.any():
            break
    steps = np.where(success, steps, spec.max_steps)
    per_step = ret / np.maximum(steps, 1)
    result = EvaluationResult(
        episodes=episodes,
        success_rate=float(100.0 * success.mean()),
        mean_steps=float(steps.mean()),
        mean_reward=float(per_step.mean()),
        collisions=float(collisions.mean()),
        final_distance=float(final_d.mean()),
        seeds=[int(s) for s in seeds],
        success=[bool(s) for s in success],
        steps=[int(s) for s in steps],
        rewards=[float(r) for r in per_step],
    )
    recordings = []
    if record:
        from sim.assignment import slots as ring_slots

        pos = np.stack(traj, axis=0)  # (T + 1, record, n, 2)
        act = np.stack(acts, axis=0) if acts else np.zeros((0, record, spec.n_agents), np.int8)
        for e in range(min(record, episodes)):
            length = int(steps[e]) if success[e] else spec.max_steps
            p = pos[: length + 1, e]
            lm = world.state.landmarks[e]
            recordings.append(
                Recording(
                    spec=spec,
                    pos=p,
                    landmarks=lm,
                    obstacles=world.state.obstacles[e],
                    slots=ring_slots(spec, p[-1:], lm[None])[0],
                    actions=act[:length, e],
                    success=bool(success[e]),
                )
            )
    return result, recordings


class RandomPolicy:
    """Uniform random actions: the floor every learner must clear."""

    def __init__(self, n_agents: int, seed: int = 0) -> None:
        self.n_agents = n_agents
        self.rng = np.random.default_rng(seed)
        self.batch = 0

    def reset(self, batch_size: int) -> None:
        self.batch = batch_size

    def act(self, obs: Obs, state: State) -> np.ndarray:
        return self.rng.integers(0, 5, size=(obs.vec.shape[0], self.n_agents))


class SlotPolicy:
    """Scripted reference controller with full information: each agent steps along the larger
    axis of the gap to its assigned slot. It ignores the others, so it collides on the way; it
    shows what an episode looks like and that success is reachable, nothing more."""

    def __init__(self, spec: ScenarioSpec) -> None:
        self.spec = spec

    def reset(self, batch_size: int) -> None:
        pass

    def act(self, obs: Obs, state: State) -> np.ndarray:
        from sim.assignment import match, slots

        target = slots(self.spec, state.pos, state.landmarks)
        _, col = match(state.pos, target)
        gap = np.take_along_axis(target, col[..., None], axis=1) - state.pos
        step = self.spec.speed * self.spec.dt
        along_x = np.abs(gap[..., 0]) >= np.abs(gap[..., 1])
        big = np.where(along_x, np.abs(gap[..., 0]), np.abs(gap[..., 1]))
        sign = np.where(along_x, gap[..., 0], gap[..., 1]) > 0
        action = np.where(along_x, np.where(sign, 1, 2), np.where(sign, 3, 4))
        return np.where(big > step / 2, action, 0)
