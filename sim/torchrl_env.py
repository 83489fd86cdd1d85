"""A TorchRL environment over the batched world, in the manner of TorchRL's `VmasEnv`.

    from sim.torchrl_env import CogrlEnv, make
    from torchrl.envs.utils import check_env_specs
    env = make("cogrl/formation-5-v0", num_envs=256, seed=0)  # or CogrlEnv("formation-5", 256)
    check_env_specs(env)
    rollout = env.rollout(100, break_when_any_done=False)  # shaped (256, 100)

`batch_size` is `[num_envs]`, and every call steps all of them at once: the world is batched, so
there is no Python loop over environments. One group of agents (`"agents"`, shape n) carries
what sim.observation builds for each agent (`("agents", "observation")`: `grid` C x G x G in
[0, 1], `vec` V, `adj` its row of the communication adjacency, itself included), its discrete
action (`("agents", "action")`, 0..4), its own reward (`("agents", "reward")`, shape 1) and infos
(`("agents", "info")`: `collided`, False at reset, and `distance`, its matched distance). The
global state for centralised critics is `"state"`. An episode ends for every agent at once, so
`done`, `terminated` (success) and `truncated` (the cap) are per environment, at the root, as in
VmasEnv. The environments that are done are reset by `reset` with a `"_reset"` mask, which
TorchRL's rollouts and collectors pass, each drawn from the world's generator in the order the
raw world's auto-reset draws them: the same seed and actions give the same episodes as
`World(spec, num_envs, seed)` after its `reset()`.

This is the one module of sim that needs torch, tensordict and torchrl; sim imports without them.
"""

from __future__ import annotations

from typing import Any

import numpy as np

try:
    import torch
    from tensordict import TensorDict, TensorDictBase
    from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
    from torchrl.envs import EnvBase
except ImportError as exc:  # pragma: no cover - exercised where torchrl is absent
    raise ImportError(
        f"sim.torchrl_env needs torch, tensordict and torchrl ({exc.name} is missing): install "
        "torchrl==0.14.1 and tensordict==0.14.3 (the dev extra pins them); the rest of sim "
        "needs none of them"
    ) from exc

from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs, global_state, state_dim
from sim.spec import ENV_IDS, PRESETS, ScenarioSpec, preset_of
from sim.spec import preset as preset_spec
from sim.state import N_ACTIONS
from sim.world import Step, World


def _spec_of(scenario: str | ScenarioSpec, overrides: dict[str, Any]) -> ScenarioSpec:
    if isinstance(scenario, ScenarioSpec):
        return scenario.replace(**overrides) if overrides else scenario
    name = scenario if scenario in PRESETS else preset_of(scenario)
    return preset_spec(name, **overrides)


class CogrlEnv(EnvBase):
    """`num_envs` environments of one scenario (a preset's name, a registered name such as
    `cogrl/containment-8-v0`, or a ScenarioSpec), with any ScenarioSpec field overridden."""

    available_envs = list(ENV_IDS)

    def __init__(
        self,
        scenario: str | ScenarioSpec,
        num_envs: int,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        group: str = "agents",
        **overrides: Any,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.spec = _spec_of(scenario, overrides)
        self.num_envs = num_envs
        self.group = group
        self.n_agents = n = self.spec.n_agents
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        self._world = World(self.spec, num_envs, seed=seed, auto_reset=False)
        self._collided = np.zeros((num_envs, n), dtype=bool)
        self._make_specs()

    def _make_specs(self) -> None:
        n, spec, dev = self.n_agents, self.spec, self.device
        assert spec.n_obstacles is not None  # ScenarioSpec.__post_init__ resolves None
        state_size = state_dim(spec)
        observation = Composite(
            grid=Bounded(0.0, 1.0, (n, N_CHANNELS, GRID, GRID), dtype=torch.float32, device=dev),
            vec=Unbounded((n, N_VECTOR), dtype=torch.float32, device=dev),
            adj=Binary(n=n, shape=(n, n), dtype=torch.bool, device=dev),
            shape=(n,),
            device=dev,
        )
        info = Composite(
            collided=Categorical(2, (n,), dtype=torch.bool, device=dev),
            distance=Unbounded((n,), dtype=torch.float32, device=dev),
            shape=(n,),
            device=dev,
        )
        self.full_observation_spec_unbatched = Composite(
            {
                self.group: Composite(observation=observation, info=info, shape=(n,), device=dev),
                "state": Unbounded((state_size,), dtype=torch.float32, device=dev),
            },
            device=dev,
        )
        action = Categorical(N_ACTIONS, (n,), dtype=torch.int64, device=dev)
        self.full_action_spec_unbatched = Composite(
            {self.group: Composite(action=action, shape=(n,), device=dev)}, device=dev
        )
        reward = Unbounded((n, 1), dtype=torch.float32, device=dev)
        self.full_reward_spec_unbatched = Composite(
            {self.group: Composite(reward=reward, shape=(n,), device=dev)}, device=dev
        )
        flag = Categorical(2, (1,), dtype=torch.bool, device=dev)
        self.full_done_spec_unbatched = Composite(
            done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), device=dev
        )

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        # No copy on the CPU: the world sees the tensor's reference to its array and does not
        # reuse that observation's buffers while it lives (World._spare_observation).
        return torch.from_numpy(array).to(self.device)

    def _output(self, obs: Obs, distance: np.ndarray, step: Step | None) -> TensorDict:
        """What reset (`step` None) or a step gives, for every environment."""
        batch, group = self.batch_size, torch.Size([self.num_envs, self.n_agents])
        agents: dict[str, Any] = {
            "observation": TensorDict(
                {
                    "grid": self._tensor(obs.grid),
                    "vec": self._tensor(obs.vec),
                    "adj": self._tensor(obs.adj),
                },
                batch_size=group,
                device=self.device,
            ),
            "info": TensorDict(
                {
                    "collided": self._tensor(self._collided),
                    "distance": self._tensor(distance.astype(np.float32)),
                },
                batch_size=group,
                device=self.device,
            ),
        }
        if step is None:  # a reset: nothing has ended
            terminated = truncated = np.zeros(self.num_envs, dtype=bool)
        else:
            terminated, truncated = step.terminated, step.truncated
            agents["reward"] = self._tensor(step.reward[..., None])
        out = {
            "state": self._tensor(global_state(self.spec, self._world.state)),
            "done": self._tensor((terminated | truncated)[:, None]),
            "terminated": self._tensor(terminated[:, None]),
            "truncated": self._tensor(truncated[:, None]),
        }
        return TensorDict(
            {self.group: TensorDict(agents, batch_size=group, device=self.device), **out},
            batch_size=batch,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            obs = self._world.reset()
            self._collided = np.zeros_like(self._collided)
        else:
            rows = np.flatnonzero(mask.reshape(self.num_envs).cpu().numpy())
            obs = self._world.reset_rows(rows)
            self._collided = self._collided.copy()
            self._collided[rows] = False
        return self._output(obs, self._world.distance, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((self.group, "action")).cpu().numpy()
        out = self._world.step(actions)
        self._collided = out.collided
        return self._output(out.obs, out.distance, out)

    def _set_seed(self, seed: int | None) -> None:
        """The generator that draws every new episode; the next reset draws from it."""
        self._world.rng = np.random.default_rng(seed)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_envs={self.num_envs}, n_agents={self.n_agents}, "
            f"kind={self.spec.kind!r}, map_size={self.spec.map_size:g}, device={self.device})"
        )


def make(
    env_id: str,
    num_envs: int,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    **overrides: Any,
) -> CogrlEnv:
    """The preset registered as `env_id` (`cogrl/formation-5-v0`, ...: sim.spec.ENV_IDS) as a
    TorchRL environment of `num_envs` environments."""
    return CogrlEnv(preset_of(env_id), num_envs, seed=seed, device=device, **overrides)
