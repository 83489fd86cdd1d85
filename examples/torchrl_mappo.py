"""MAPPO built from TorchRL's own parts on a cogrl scenario, judged by cogrl's evaluation protocol.

    python -m examples.torchrl_mappo --env cogrl/formation-5-v0 --frames 40000 --seed 0

What a researcher who lives in TorchRL would write, after TorchRL's multi-agent PPO tutorial: the
batched `sim.torchrl_env.CogrlEnv`, a `Collector`, `MultiAgentMLP` actor (shared
parameters, each agent its own observation) and centralised critic (MAPPO), `ClipPPOLoss` with
GAE, and a replay buffer sampled without replacement. Nothing here is cogrl's learning code
(learn/), and the hyperparameters are the tutorial's, untuned: the point is the comparison.

A frame is one step of one environment (all its agents), the unit of a cogrl job's budget, so
`--frames 40000` is the budget of a cogrl formation-5 run. The trained actor is then evaluated
by `sim.evaluation.evaluate`, the function that scores the service's own policies: greedy
actions, episodes on the test seeds (2e9 + i) that nothing is tuned on, and success as
docs/scenarios.md defines it. `make bench-torchrl` runs it over seeds 0, 1 and 2 and writes
docs/results.md's "TorchRL MAPPO on our env" section beside the service's own rows.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torch.distributions import Categorical
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.modules import MultiAgentMLP, ProbabilisticActor
from torchrl.objectives import ClipPPOLoss, ValueEstimators

from sim.evaluation import EvaluationResult, evaluate, test_seeds, validation_seeds
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs
from sim.spec import preset_of
from sim.state import N_ACTIONS, State
from sim.torchrl_env import CogrlEnv, make

GROUP = "agents"
FLAT = (GROUP, "flat")
OBS_SIZE = N_CHANNELS * GRID * GRID + N_VECTOR


@dataclass(frozen=True)
class Config:
    """TorchRL's multi-agent PPO tutorial's settings, with its frames per batch cut so that a
    40,000-frame budget is ten whole batches (50 environments of 80-step episodes)."""

    env_id: str = "cogrl/formation-5-v0"
    frames: int = 40_000
    seed: int = 0
    frames_per_batch: int = 4_000
    num_envs: int = 50
    epochs: int = 30
    minibatch_size: int = 400
    lr: float = 3e-4
    max_grad_norm: float = 1.0
    clip_epsilon: float = 0.2
    gamma: float = 0.99
    lmbda: float = 0.9
    entropy_coef: float = 1e-4
    hidden: int = 256
    depth: int = 2
    curve_episodes: int = 10  # validation seeds, after every batch


@dataclass
class Outcome:
    config: dict[str, Any]
    frames: int
    wall_s: float
    batches: list[dict[str, float]] = field(default_factory=list)
    evaluation: dict[str, Any] | None = None


def flatten(grid: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
    """An agent's egocentric grid and its vector, as one flat input for an MLP."""
    return torch.cat([grid.flatten(-3), vec], dim=-1)


def build(
    env: CogrlEnv, cfg: Config
) -> tuple[ProbabilisticActor, TensorDictSequential, MultiAgentMLP]:
    """The actor (each agent's own observation, parameters shared), MAPPO's critic (every
    agent's observation, centralised), both reading the flat observation, and the actor's
    logits network."""
    n = env.n_agents
    flat = TensorDictModule(
        flatten,
        in_keys=[(GROUP, "observation", "grid"), (GROUP, "observation", "vec")],
        out_keys=[FLAT],
    )

    def mlp(outputs: int, centralised: bool) -> MultiAgentMLP:
        return MultiAgentMLP(
            n_agent_inputs=OBS_SIZE,
            n_agent_outputs=outputs,
            n_agents=n,
            centralised=centralised,
            share_params=True,
            device=env.device,
            depth=cfg.depth,
            num_cells=cfg.hidden,
            activation_class=nn.Tanh,
        )

    policy_net = mlp(N_ACTIONS, False)
    logits = TensorDictModule(policy_net, in_keys=[FLAT], out_keys=[(GROUP, "logits")])
    actor = ProbabilisticActor(
        module=TensorDictSequential(flat, logits),
        spec=env.full_action_spec_unbatched[GROUP, "action"],
        in_keys=[(GROUP, "logits")],
        out_keys=[(GROUP, "action")],
        distribution_class=Categorical,
        return_log_prob=True,
    )
    value = TensorDictModule(mlp(1, True), in_keys=[FLAT], out_keys=[(GROUP, "state_value")])
    return actor, TensorDictSequential(flat, value), policy_net


class Greedy:
    """The trained actor as the evaluation protocol drives a policy (sim.evaluation.Policy):
    the most likely action of each agent, from its own observation only."""

    def __init__(self, policy_net: MultiAgentMLP) -> None:
        self.policy_net = policy_net

    def reset(self, batch_size: int) -> None:
        pass

    @torch.no_grad()
    def act(self, obs: Obs, state: State) -> np.ndarray:
        x = flatten(torch.from_numpy(obs.grid), torch.from_numpy(obs.vec))
        return self.policy_net(x).argmax(-1).numpy()


def _agents_flags(data: TensorDictBase) -> None:
    # The env ends an episode for every agent at once (done at the root, as VmasEnv); the loss
    # and GAE read them beside each agent's reward, so they are expanded there.
    shape = data.get(("next", GROUP, "reward")).shape
    for key in ("done", "terminated"):
        data.set(("next", GROUP, key), data.get(("next", key)).unsqueeze(-1).expand(shape))


def train(cfg: Config, evaluate_episodes: int = 100) -> tuple[Outcome, Greedy]:
    """Train MAPPO for `cfg.frames` frames, then evaluate greedily on `evaluate_episodes` test
    seeds (0: no evaluation)."""
    torch.manual_seed(cfg.seed)
    env = make(cfg.env_id, cfg.num_envs, seed=cfg.seed)
    spec = env.spec
    actor, critic, policy_net = build(env, cfg)
    greedy = Greedy(policy_net)
    collector = Collector(
        env,
        actor,
        frames_per_batch=cfg.frames_per_batch,
        total_frames=cfg.frames,
        auto_register_policy_transforms=False,  # the policy keeps no state between steps
    )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(cfg.frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=cfg.minibatch_size,
    )
    loss = ClipPPOLoss(
        actor_network=actor,
        critic_network=critic,
        clip_epsilon=cfg.clip_epsilon,
        entropy_coeff=cfg.entropy_coef,
        normalize_advantage=False,
    )
    loss.set_keys(
        reward=(GROUP, "reward"),
        action=(GROUP, "action"),
        sample_log_prob=(GROUP, "action_log_prob"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.lmbda)
    optim = torch.optim.Adam(loss.parameters(), cfg.lr)
    outcome = Outcome(config=asdict(cfg), frames=0, wall_s=0.0)
    started = time.perf_counter()
    for data in collector:
        _agents_flags(data)
        with torch.no_grad():
            loss.value_estimator(
                data,
                params=loss.critic_network_params,
                target_params=loss.target_critic_network_params,
            )
        buffer.extend(data.reshape(-1))
        for _ in range(cfg.epochs):
            for _ in range(cfg.frames_per_batch // cfg.minibatch_size):
                parts = loss(buffer.sample())
                total = parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), cfg.max_grad_norm)
                optim.step()
                optim.zero_grad()
        collector.update_policy_weights_()
        outcome.frames += data.numel()
        point = {
            "frames": float(outcome.frames),
            "reward": float(data.get(("next", GROUP, "reward")).mean()),
            "loss": float(total.detach()),
        }
        if cfg.curve_episodes:
            curve, _ = evaluate(
                greedy, spec, cfg.curve_episodes, validation_seeds(cfg.curve_episodes)
            )
            point["validation_success"] = curve.success_rate
        outcome.batches.append(point)
    collector.shutdown()
    outcome.wall_s = time.perf_counter() - started
    if evaluate_episodes:
        result: EvaluationResult
        result, _ = evaluate(greedy, spec, evaluate_episodes, test_seeds(evaluate_episodes))
        outcome.evaluation = result.summary()
    return outcome, greedy


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--env", default=Config.env_id, help="a registered name (sim.spec.ENV_IDS)")
    ap.add_argument("--frames", type=int, default=Config.frames, help="env steps to train")
    ap.add_argument("--seed", type=int, default=Config.seed)
    ap.add_argument("--episodes", type=int, default=100, help="test episodes to evaluate")
    args = ap.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines go to stdout
    preset_of(args.env)  # an unknown name fails here, with the registered ones listed
    outcome, _ = train(Config(env_id=args.env, frames=args.frames, seed=args.seed), args.episodes)
    print(json.dumps(asdict(outcome), indent=2))


if __name__ == "__main__":
    main()
