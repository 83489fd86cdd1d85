"""PettingZoo environments over one environment of the batched world: a ParallelEnv, and the
AEC env PettingZoo's own conversion and wrappers make of it.

    from sim.pettingzoo_env import env, make, parallel_env
    penv = parallel_env("containment-8", map_size=6.0)
    obs, infos = penv.reset(seed=1)
    obs, rewards, terminations, truncations, infos = penv.step({a: 0 for a in penv.agents})
    aec = env("formation-5")                     # agent by agent, through parallel_to_aec
    penv = make("cogrl/formation-5-v0")          # a preset by its registered, versioned name,
    penv = pettingzoo.make("parallel", "cogrl/formation-5-v0")  # which PettingZoo's registry has

Each agent observes a Dict: its grid (C x G x G), its vector and its row of the communication
adjacency (which agents it may exchange messages with, itself included). `state()` is the global
state for centralised critics. An episode ends for every agent at once (success or the cap), as
in the world; the cap is the spec's `max_steps`, and `max_cycles` (which PettingZoo's tests set)
is not read. Every agent's infos carry the same keys at reset and at every step (libraries such
as TorchRL build their info spec from reset's): `episode_seed`, `collided` (False at reset:
nothing has moved) and `distance` (its matched distance, the starting one at reset).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import pettingzoo
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import parallel_to_aec, wrappers

from sim.evaluation import TRAIN_SEED_LIMIT
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs, global_state, state_dim
from sim.spec import ENV_IDS, ScenarioSpec
from sim.spec import preset as preset_spec
from sim.state import N_ACTIONS
from sim.world import World


class CogrlParallelEnv(ParallelEnv):
    metadata = {"name": "cogrl_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, spec: ScenarioSpec, render_mode: str | None = None) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.spec = spec
        self.render_mode = render_mode
        self.possible_agents = [f"agent_{i}" for i in range(spec.n_agents)]
        self.agents: list[str] = []
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        n = spec.n_agents
        # One object per agent, made once: PettingZoo's tests require `is`-identical spaces.
        self._obs_spaces = {
            a: spaces.Dict(
                {
                    "grid": spaces.Box(0.0, 1.0, (N_CHANNELS, GRID, GRID), np.float32),
                    "vec": spaces.Box(-np.inf, np.inf, (N_VECTOR,), np.float32),
                    "adj": spaces.MultiBinary(n),
                }
            )
            for a in self.possible_agents
        }
        self._act_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        assert spec.n_obstacles is not None  # ScenarioSpec.__post_init__ resolves None
        size = state_dim(spec)
        self.state_space = spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self._world = World(spec, 1, seed=0, auto_reset=False)
        self._seeds = np.random.default_rng()
        self._episode_seed = 0
        self._obs: Obs | None = None

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        # A seed fixes this episode and every unseeded one after it; each episode is drawn from
        # its own episode seed, exactly as World.reset(seeds) draws it.
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        self._episode_seed = int(self._seeds.integers(TRAIN_SEED_LIMIT))
        self._obs = self._world.reset([self._episode_seed])
        self.agents = list(self.possible_agents)
        collided = np.zeros(self.spec.n_agents, dtype=bool)
        return self._per_agent(self._obs), self._infos(collided, self._world.distance[0])

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() after the episode ended; call reset()")
        act = np.zeros((1, self.spec.n_agents), dtype=np.int64)
        for agent, a in actions.items():
            act[0, self._index[agent]] = int(a)
        out = self._world.step(act)
        self._obs = out.obs
        agents = self.agents
        done_ok, done_cap = bool(out.terminated[0]), bool(out.truncated[0])
        obs = self._per_agent(out.obs)
        rewards = {a: float(out.reward[0, self._index[a]]) for a in agents}
        terminations = {a: done_ok for a in agents}
        truncations = {a: done_cap for a in agents}
        infos = self._infos(out.collided[0], out.distance[0])
        if done_ok or done_cap:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        return global_state(self.spec, self._world.state)[0]

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            return None
        from sim.render import snapshot_rgb

        return snapshot_rgb(self.spec, self._world.state, self._world._slots)

    def close(self) -> None:
        pass

    def _infos(self, collided: np.ndarray, distance: np.ndarray) -> dict[str, dict[str, Any]]:
        return {
            a: {
                "episode_seed": self._episode_seed,
                "collided": bool(collided[i]),
                "distance": float(distance[i]),
            }
            for a, i in self._index.items()
        }

    def _per_agent(self, obs: Obs) -> dict[str, dict[str, np.ndarray]]:
        return {
            a: {"grid": obs.grid[0, i], "vec": obs.vec[0, i], "adj": obs.adj[0, i].astype(np.int8)}
            for a, i in ((a, self._index[a]) for a in self.possible_agents)
        }


def parallel_env(
    preset: str = "formation-5", render_mode: str | None = None, **overrides: Any
) -> CogrlParallelEnv:
    """The named preset (sim.spec.PRESETS) with any ScenarioSpec field overridden."""
    return CogrlParallelEnv(preset_spec(preset, **overrides), render_mode=render_mode)


def env(preset: str = "formation-5", render_mode: str | None = None, **overrides: Any) -> AECEnv:
    """The same environment agent by agent (AEC), made as PettingZoo makes its own parallel
    environments' AEC form: `parallel_to_aec` (which enforces the call order) inside the standard
    `AssertOutOfBoundsWrapper`, which refuses an action outside an agent's space."""
    return wrappers.AssertOutOfBoundsWrapper(
        parallel_to_aec(parallel_env(preset, render_mode=render_mode, **overrides))
    )


def make(
    env_id: str,
    api: Literal["parallel", "aec"] = "parallel",
    render_mode: str | None = None,
    **overrides: Any,
) -> ParallelEnv | AECEnv:
    """The preset registered as `env_id` (`cogrl/formation-5-v0`, ...: sim.spec.ENV_IDS),
    parallel or AEC, with any ScenarioSpec field overridden: `pettingzoo.make(api, env_id, ...)`,
    which finds the names once this module is imported."""
    if api not in ("parallel", "aec"):
        raise ValueError(f"api must be 'parallel' or 'aec', got {api!r}")
    return pettingzoo.make(api, env_id, render_mode=render_mode, **overrides)


# Every preset under its stable, versioned name in PettingZoo's own registry (Gymnasium's id
# form; gymnasium.make is for single-agent environments, so Gymnasium's registry is left alone).
for _name, _preset in ENV_IDS.items():
    pettingzoo.register("parallel", _name, entry_point=parallel_env, kwargs={"preset": _preset})
    pettingzoo.register("aec", _name, entry_point=env, kwargs={"preset": _preset})

__all__ = ["ENV_IDS", "CogrlParallelEnv", "env", "make", "parallel_env"]
