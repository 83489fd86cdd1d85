"""The state of a batch of environments: everything that determines their future."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim.spec import ScenarioSpec

N_ACTIONS = 5
# 0 stay, 1 +x, 2 -x, 3 +y, 4 -y (docs/scenarios.md, "World (paper, section 5)")
ACTION_VECTORS = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)


class State(NamedTuple):
    """Arrays with a leading batch axis, so a learner can store states (its replay buffer keeps
    states, not observations) and `observe` can rebuild any observation from one."""

    pos: np.ndarray  # (B, n, 2) agent centres, metres
    landmarks: np.ndarray  # (B, m, 2)
    obstacles: np.ndarray  # (B, L, 2); fixed per scenario, kept per row for replay
    t: np.ndarray  # (B,) steps taken in the episode
    last_action: np.ndarray  # (B, n) int8

    def take(self, index: np.ndarray) -> State:
        return State(*(a[index] for a in self))

    @staticmethod
    def concat(parts: list[State]) -> State:
        return State(*(np.concatenate(a) for a in zip(*parts)))


def solids(spec: ScenarioSpec, state: State) -> np.ndarray:
    """(B, S, 2) centres of the disks agents may not enter: obstacles, then landmark bodies."""
    if spec.embodied_landmarks:
        return np.concatenate([state.obstacles, state.landmarks], axis=1)
    return state.obstacles
