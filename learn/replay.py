"""Experience replay that keeps simulator states, not observations.

An observation of 15 agents is ~8.5k floats; the state that produces it is ~40. Storing states
and rebuilding observations with `sim.observe` when a minibatch is drawn keeps a 200k buffer in a
few tens of MB and makes the buffer part of a small, exact checkpoint.

Rows are stored small (positions float32, times int16, actions int8, priorities float32) and drawn
as the simulator's types (float64, int32, int64), so a checkpoint of the buffer is the buffer and
a resumed run replays the uninterrupted one bit for bit. `row_bytes` is what one row costs;
`replay_capacity` caps a run's buffers at REPLAY_LIMIT bytes, which keeps every checkpoint under
learn.common.CHECKPOINT_LIMIT whatever the team size (docs/decisions.md, "Files that run code").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim.spec import LIMITS, ScenarioSpec
from sim.state import N_ACTIONS, State

# The bytes that a run's replay buffers may take together (in memory and in its checkpoint). At
# 200 agents a row is ~5 kB, so 256 MiB holds ~51,000 rows; every preset fits 200,000 in it.
REPLAY_LIMIT = 256 * 2**20
# How a state is kept in a row, and the type it is drawn as (that of sim.world's states).
STATE_STORED: dict[str, type] = dict(
    pos=np.float32, landmarks=np.float32, obstacles=np.float32, t=np.int16, last_action=np.int8
)
STATE_DRAWN: dict[str, type] = dict(
    pos=np.float64, landmarks=np.float64, obstacles=np.float64, t=np.int32, last_action=np.int8
)
assert LIMITS["max_steps"][1] < 2**15 and N_ACTIONS < 2**7  # int16 steps and int8 actions hold


def _layout(spec: ScenarioSpec) -> dict[str, tuple[tuple[int, ...], type]]:
    """Each array of a row (besides the two states): its shape and stored type."""
    n = spec.n_agents
    return {
        "actions": ((n,), np.int8),
        "reward": ((n,), np.float32),
        "terminated": ((), np.bool_),
        "priority": ((), np.float32),
    }


def _state_layout(spec: ScenarioSpec) -> dict[str, tuple[tuple[int, ...], type]]:
    n, m, o = spec.n_agents, spec.n_landmarks, spec.n_obstacles
    assert o is not None  # ScenarioSpec.__post_init__ resolves None
    shapes = {"pos": (n, 2), "landmarks": (m, 2), "obstacles": (o, 2), "t": (), "last_action": (n,)}
    return {k: (shape, STATE_STORED[k]) for k, shape in shapes.items()}


def row_bytes(spec: ScenarioSpec) -> int:
    """Bytes of one stored transition: the state before, the state after, actions, rewards, the
    success flag and the priority (23 n + 16 m + 16 L + 9 for n agents, m landmarks, L obstacles)."""

    def size(layout: dict[str, tuple[tuple[int, ...], type]]) -> int:
        return sum(int(np.prod(shape)) * np.dtype(t).itemsize for shape, t in layout.values())

    return 2 * size(_state_layout(spec)) + size(_layout(spec))


def replay_capacity(
    specs: list[ScenarioSpec], buffer_size: int, n_envs: int, least_blocks: int
) -> int:
    """Rows of each of a run's buffers (one per spec): `buffer_size` in whole vector steps of
    `n_envs` rows, at least `least_blocks` of them, and no more than REPLAY_LIMIT holds for all
    the buffers together. The cap applies only to large teams with large buffers."""
    fits = REPLAY_LIMIT // sum(row_bytes(s) for s in specs) // n_envs
    return max(min(buffer_size // n_envs, fits), least_blocks) * n_envs


class Replay:
    def __init__(self, spec: ScenarioSpec, capacity: int, rng: np.random.Generator) -> None:
        self.capacity, self.rng = capacity, rng
        self.size = self.cursor = 0

        def arrays(layout: dict[str, tuple[tuple[int, ...], type]]) -> dict[str, np.ndarray]:
            return {k: np.zeros((capacity, *shape), dtype=t) for k, (shape, t) in layout.items()}

        self.now, self.next = arrays(_state_layout(spec)), arrays(_state_layout(spec))
        rest = arrays(_layout(spec))
        self.actions, self.reward, self.terminated = (
            rest["actions"],
            rest["reward"],
            rest["terminated"],
        )
        # Prioritised replay (Schaul et al. 2016, proportional): each row's priority^alpha; new rows
        # get the largest seen so far, so every transition is replayed at least once soon. Sums
        # over them are taken in float64 (float32 cumulative sums of 200k rows lose the small ones).
        self.priority = rest["priority"]
        self.max_priority = 1.0

    def nbytes(self) -> int:
        """Bytes the buffer holds (capacity rows of `row_bytes`)."""
        arrays = [*self.now.values(), *self.next.values()]
        arrays += [self.actions, self.reward, self.terminated, self.priority]
        return sum(a.nbytes for a in arrays)

    def add(
        self,
        state: State,
        actions: np.ndarray,
        reward: np.ndarray,
        terminated: np.ndarray,
        next_state: State,
    ) -> None:
        rows = (self.cursor + np.arange(len(actions))) % self.capacity
        for store, s in ((self.now, state), (self.next, next_state)):
            for name, value in s._asdict().items():
                store[name][rows] = value
        self.actions[rows], self.reward[rows], self.terminated[rows] = actions, reward, terminated
        self.priority[rows] = self.max_priority
        self.cursor = int((self.cursor + len(actions)) % self.capacity)
        self.size = min(self.size + len(actions), self.capacity)

    def sample(self, batch: int) -> tuple[State, np.ndarray, np.ndarray, np.ndarray, State]:
        return self._transitions(self.rng.integers(0, self.size, size=batch))

    def _transitions(
        self, idx: np.ndarray
    ) -> tuple[State, np.ndarray, np.ndarray, np.ndarray, State]:
        now, nxt = _drawn(self.now, idx), _drawn(self.next, idx)
        return now, self.actions[idx].astype(np.int64), self.reward[idx], self.terminated[idx], nxt

    def sample_prioritised(
        self, batch: int, beta: float
    ) -> tuple[np.ndarray, np.ndarray, tuple[State, np.ndarray, np.ndarray, np.ndarray, State]]:
        """Like `sample`, drawn in proportion to the stored priorities. Returns the rows (for
        `update_priorities`), importance weights (N P(i))^-beta over their maximum, and the batch."""
        p = self.priority[: self.size].astype(np.float64)
        total = p.sum()
        idx = np.minimum(
            np.searchsorted(np.cumsum(p), self.rng.random(batch) * total, side="right"),
            self.size - 1,
        )
        weights = (self.size * p[idx] / total) ** -beta
        return idx, (weights / weights.max()).astype(np.float32), self._transitions(idx)

    def update_priorities(self, idx: np.ndarray, td_error: np.ndarray, alpha: float) -> None:
        """Priority of each row: (|TD error| + 1e-3)^alpha (the caller passes a row's largest error
        over its agents)."""
        priority = (np.abs(td_error) + 1e-3) ** alpha
        self.priority[idx] = priority
        self.max_priority = max(self.max_priority, float(priority.max()))

    def sample_sequences(
        self, batch: int, length: int, n_envs: int
    ) -> tuple[State, np.ndarray, np.ndarray, np.ndarray, State]:
        """`batch` runs of `length` consecutive steps of one environment each (recurrent learners).

        Needs a capacity that is a multiple of `n_envs` and adds of `n_envs` rows: then vector step
        v occupies one block of rows and an environment's history is a stride through the blocks.
        States come time-major and flat (length * batch rows); the rest shaped (length, batch, ...).
        A run may cross an episode boundary: its `t == 0` rows say where the next episode starts.
        """
        blocks, filled = self.capacity // n_envs, self.size // n_envs
        newest = (self.cursor // n_envs - 1) % blocks
        age = self.rng.integers(length - 1, filled, size=batch)  # of the run's first block
        env = self.rng.integers(0, n_envs, size=batch)
        steps = ((newest - age)[None, :] + np.arange(length)[:, None]) % blocks
        idx = (steps * n_envs + env[None, :]).reshape(-1)
        now, nxt = _drawn(self.now, idx), _drawn(self.next, idx)
        lead = (length, batch)
        return (
            now,
            self.actions[idx].astype(np.int64).reshape(*lead, -1),
            self.reward[idx].reshape(*lead, -1),
            self.terminated[idx].reshape(lead),
            nxt,
        )

    def sample_nstep(
        self, batch: int, steps: int, gamma: float, n_envs: int, max_steps: int
    ) -> tuple[State, np.ndarray, np.ndarray, np.ndarray, State]:
        """`batch` transitions with `steps`-step returns: the discounted sum of one environment's
        next `steps` rewards, cut where its episode ends. Returns (state, actions, return,
        discount, bootstrap state): the target is return + discount * max_a Q(bootstrap state, a),
        with discount gamma^k after k steps, and 0 after a success (a cap still bootstraps, as the
        one-step target does: time is in the observation). Same block layout as
        `sample_sequences`; the run's last step is at most the newest vector step."""
        blocks, filled = self.capacity // n_envs, self.size // n_envs
        newest = (self.cursor // n_envs - 1) % blocks
        age = self.rng.integers(steps - 1, filled, size=batch)
        env = self.rng.integers(0, n_envs, size=batch)
        rows = ((newest - age)[None, :] + np.arange(steps)[:, None]) % blocks * n_envs + env[
            None, :
        ]  # (k, b)
        success = self.terminated[rows]
        ends = success | (self.next["t"][rows] >= max_steps)
        # Step k counts while no earlier step of the run ended its episode.
        live = np.concatenate(
            [np.ones((1, batch), bool), ~np.cumsum(ends, axis=0)[:-1].astype(bool)]
        )
        powers = gamma ** np.arange(steps, dtype=np.float64)
        ret = (
            (self.reward[rows] * (powers[:, None] * live)[..., None]).sum(axis=0).astype(np.float32)
        )
        last = live.sum(axis=0) - 1  # index of the run's last counted step
        last_row = rows[last, np.arange(batch)]
        discount = (gamma ** (last + 1.0)) * ~success[last, np.arange(batch)]
        now, boot = _drawn(self.now, rows[0]), _drawn(self.next, last_row)
        return now, self.actions[rows[0]].astype(np.int64), ret, discount.astype(np.float32), boot

    def state_dict(self) -> dict[str, Any]:
        keep = slice(0, self.size)
        return {
            "size": self.size,
            "cursor": self.cursor,
            "rng": self.rng.bit_generator.state,
            "now": {k: v[keep].copy() for k, v in self.now.items()},
            "next": {k: v[keep].copy() for k, v in self.next.items()},
            "actions": self.actions[keep].copy(),
            "reward": self.reward[keep].copy(),
            "terminated": self.terminated[keep].copy(),
            "priority": self.priority[keep].copy(),
            "max_priority": self.max_priority,
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.size, self.cursor = d["size"], d["cursor"]
        self.rng.bit_generator.state = d["rng"]
        keep = slice(0, self.size)
        for store, saved in ((self.now, d["now"]), (self.next, d["next"])):
            for k, v in saved.items():
                store[k][keep] = v
        self.actions[keep], self.reward[keep], self.terminated[keep] = (
            d["actions"],
            d["reward"],
            d["terminated"],
        )
        if "priority" in d:  # checkpoints from before prioritised replay resume uniform
            self.priority[keep], self.max_priority = d["priority"], d["max_priority"]
        else:
            self.priority[keep] = 1.0


def _drawn(store: dict[str, np.ndarray], idx: np.ndarray) -> State:
    """Rows of a state as the simulator's types (sim.observe and the kernels take float64)."""
    return State(**{k: v[idx].astype(STATE_DRAWN[k], copy=False) for k, v in store.items()})
