"""The batched world: B environments of n agents stepped at once, arrays shaped (B, n, ...)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np

from sim import kernels, layout
from sim.assignment import match, slots
from sim.observation import Obs, observe
from sim.spec import ScenarioSpec
from sim.state import ACTION_VECTORS, N_ACTIONS, State, solids


@dataclass
class Step:
    """What one step returns. On auto-reset the finished rows of `obs` already show the new
    episode; `final_state` holds the state each row reached before any reset."""

    obs: Obs
    reward: np.ndarray  # (B, n) float32, each agent's own: -min(d_i, clip) - penalty * collided_i
    terminated: np.ndarray  # (B,) success
    truncated: np.ndarray  # (B,) episode cap reached without success
    collided: np.ndarray  # (B, n) bool
    distance: np.ndarray  # (B, n) matched distance d_i
    final_state: State

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated

    @property
    def team_reward(self) -> np.ndarray:
        """(B,) the mean of the agents' own rewards: what every table's "Rewards" column reports."""
        return self.reward.mean(axis=1)


def new_episodes(
    spec: ScenarioSpec, rng: np.random.Generator, obs_xy: np.ndarray, count: int
) -> State:
    lm = layout.landmarks(spec, rng, obs_xy, count)
    obstacles = np.broadcast_to(obs_xy, (count, *obs_xy.shape)).copy()
    solid = np.concatenate([obstacles, lm], axis=1) if spec.embodied_landmarks else obstacles
    pos = layout.agents(spec, rng, solid, count)
    return State(
        pos=pos,
        landmarks=lm,
        obstacles=obstacles,
        t=np.zeros(count, dtype=np.int32),
        last_action=np.zeros((count, spec.n_agents), dtype=np.int8),
    )


def move(spec: ScenarioSpec, state: State, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-order update; walls clip, solids push back to their surface.

    Returns (new positions, touching a solid (B, n)).
    """
    step = ACTION_VECTORS[actions] * (spec.speed * spec.dt)
    return kernels.move(
        np.ascontiguousarray(state.pos, dtype=np.float64),
        step,
        np.ascontiguousarray(solids(spec, state), dtype=np.float64),
        spec.map_size / 2 - spec.agent_radius,
        spec.obstacle_radius + spec.agent_radius,
    )


def agent_contacts(spec: ScenarioSpec, pos: np.ndarray) -> np.ndarray:
    """(B, n) agents closer than two radii to another agent."""
    return kernels.contacts(np.ascontiguousarray(pos, dtype=np.float64), 2 * spec.agent_radius)


def outcome(
    spec: ScenarioSpec,
    pos: np.ndarray,
    slot_pos: np.ndarray,
    collided: np.ndarray,
    matching: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each agent's own reward (B, n), success (B,) and matched distance (B, n) of positions
    (docs/scenarios.md, "Reward and credit"): agent i is paid -min(d_i, clip) - penalty * collided_i,
    with d_i from the team's optimal matching (`matching`, when the caller has it); the team
    reward is their mean over agents."""
    dist, _ = match(pos, slot_pos) if matching is None else matching
    reward = (-np.minimum(dist, spec.distance_clip) - spec.collision_penalty * collided).astype(
        np.float32
    )
    # (B, n) reduced over axis 1 is an array; numpy's stubs allow a scalar for any input.
    success = cast(np.ndarray, (dist < spec.success_threshold).all(axis=1) & ~collided.any(axis=1))
    return reward, success, dist


class World:
    """B environments of one scenario. Deterministic for a seed, bit for bit."""

    def __init__(
        self, spec: ScenarioSpec, batch_size: int, seed: int, auto_reset: bool = True
    ) -> None:
        layout.check_feasible(spec)
        self.spec = spec
        self.batch_size = batch_size
        self.auto_reset = auto_reset
        self.rng = np.random.default_rng(seed)
        self.obstacles = layout.obstacles(spec)
        self._observations: list[Obs] = []
        self.state = new_episodes(spec, self.rng, self.obstacles, batch_size)
        self._match_state()

    def _match_state(self) -> None:
        """The current state's slots and the matching (distance and slot index), which the next
        observation reads; step keeps the reward's matching instead, so each step matches once."""
        self._slots = slots(self.spec, self.state.pos, self.state.landmarks)
        self._distance, self._assigned = match(self.state.pos, self._slots)

    @property
    def distance(self) -> np.ndarray:
        """(B, n) each agent's distance to the slot the team's optimal matching gives it in the
        current state: a step's `Step.distance`, and the starting one after a reset."""
        return self._distance

    def reset(self, seeds: Sequence[int] | None = None) -> Obs:
        """Start new episodes; with `seeds`, episode b is drawn from its own seed alone."""
        if seeds is None:
            self.state = new_episodes(self.spec, self.rng, self.obstacles, self.batch_size)
        else:
            if len(seeds) != self.batch_size:
                raise ValueError(f"need {self.batch_size} seeds, got {len(seeds)}")
            # One generator per episode so that an episode does not depend on its batch.
            parts = [
                new_episodes(self.spec, np.random.default_rng([int(s), 0xE915]), self.obstacles, 1)
                for s in seeds
            ]
            self.state = State.concat(parts)
        self._match_state()
        return self.observe()

    def observe(self) -> Obs:
        spare = self._spare_observation()
        obs = observe(self.spec, self.state, self._slots, spare, self._assigned)
        if spare is None:
            self._observations = (self._observations + [obs])[-2:]
        return obs

    def reset_rows(self, rows: Sequence[int] | np.ndarray) -> Obs:
        """Start new episodes in the rows given, drawn from the world's generator as an
        auto-reset draws them, and observe every row (the others as they are)."""
        rows = np.asarray(rows, dtype=np.intp)
        if len(rows):
            self._reset_rows(rows)
        return self.observe()

    def _spare_observation(self) -> Obs | None:
        """An earlier observation that nobody holds any more, to be overwritten in place.

        A fresh 35 MB grid (B = 1024, n = 15) pays its page faults on every step. Whatever can
        still read an old observation holds a reference to it or to its arrays (the Obs, a Step,
        a view, a torch tensor from torch.from_numpy), so reference counts of only our own
        references prove that overwriting it is invisible to everyone else.
        """
        for obs in self._observations:
            # The Obs: our list, `obs`, getrefcount's argument. Each array: the Obs, `a`, the argument.
            if sys.getrefcount(obs) == 3 and all(sys.getrefcount(a) == 3 for a in obs):
                return obs
        return None

    def snapshot(self) -> dict:
        """Everything needed to continue bit for bit: the state and the generator's position."""
        return {"state": tuple(a.copy() for a in self.state), "rng": self.rng.bit_generator.state}

    def restore(self, snap: dict) -> None:
        self.state = State(*snap["state"])
        self.rng.bit_generator.state = snap["rng"]
        self._match_state()

    def step(self, actions: np.ndarray) -> Step:
        spec, state = self.spec, self.state
        actions = np.asarray(actions)
        if actions.shape != (self.batch_size, spec.n_agents):
            raise ValueError(
                f"actions must be shaped {(self.batch_size, spec.n_agents)}, got {actions.shape}"
            )
        if actions.min(initial=0) < 0 or actions.max(initial=0) >= N_ACTIONS:
            raise ValueError(f"actions must lie in 0..{N_ACTIONS - 1}")
        pos, touching = move(spec, state, actions)
        collided = touching | agent_contacts(spec, pos)
        slot_pos = slots(spec, pos, state.landmarks)
        matching = match(pos, slot_pos)
        reward, success, dist = outcome(spec, pos, slot_pos, collided, matching)
        t = state.t + 1
        truncated = ~success & (t >= spec.max_steps)
        final = State(pos, state.landmarks, state.obstacles, t, actions.astype(np.int8))
        self.state, self._slots = final, slot_pos
        self._distance, self._assigned = matching
        done = success | truncated
        if self.auto_reset and done.any():
            self._reset_rows(np.flatnonzero(done))
        return Step(
            obs=self.observe(),
            reward=reward,
            terminated=success,
            truncated=truncated,
            collided=collided,
            distance=dist,
            final_state=final,
        )

    def _reset_rows(self, rows: np.ndarray) -> None:
        fresh = new_episodes(self.spec, self.rng, self.obstacles, len(rows))
        merged = [a.copy() for a in self.state]
        for a, f in zip(merged, fresh):
            a[rows] = f
        self.state = State(*merged)
        # Both arrays are the world's own (nothing outside the world holds them), so they are
        # updated in place; only the fresh episodes need matching, the rest keep the reward's.
        self._slots[rows] = slots(self.spec, fresh.pos, fresh.landmarks)
        fresh_distance, self._assigned[rows] = match(fresh.pos, self._slots[rows])
        # The step's distance array is the caller's Step.distance: a new one, not written in place.
        self._distance = self._distance.copy()
        self._distance[rows] = fresh_distance
