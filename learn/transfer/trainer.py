"""TRANSFER (Agarwal, Kumar, Sycara 2019; code sumitsk/marl_transfer): one policy shared by all
agents, attention message passing between agents masked beyond the communication radius, trained
with PPO and GAE.

The network: the grid encoder (the one CRL-CBAM uses, without CBAM), `rounds` residual rounds of
the masked multi-head attention of nets.GraphAttention, then a categorical head and a value head
per agent. Each agent's advantage comes from its reward (its own, or the team mean with
`credit="team"`, TRANSFER's original signal) and its value, with the shared parameters updated
from all of them. The episode cap is in
the observation (time / cap), so an episode that reaches it ends without bootstrapping.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

from learn.common import (
    CHECKPOINT_OVERHEAD,
    Checkpoint,
    ProgressFn,
    StopRule,
    TrainingLoop,
    TrainOutcome,
    WorldState,
    adam_bytes,
    credited,
    load_warm_start,
    module_device,
    obs_tensors,
    on_device,
    optimise,
    seed_everything,
    tensor_bytes,
    world_bytes,
)
from learn.nets import GraphAttention, GridEncoder
from learn.transfer.params import TransferParams
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs
from sim.spec import ScenarioSpec
from sim.state import N_ACTIONS, State
from sim.world import World

NAME = "transfer"


class ActorCritic(nn.Module):
    def __init__(self, hp: TransferParams) -> None:
        super().__init__()
        self.encoder = GridEncoder(
            N_CHANNELS, GRID, N_VECTOR, hp.channels, hp.hidden, conv_layers=hp.conv_layers
        )  # no CBAM
        self.rounds = nn.ModuleList(
            GraphAttention(hp.hidden, hp.heads, hp.head_dim) for _ in range(hp.rounds)
        )
        self.pi = nn.Linear(hp.hidden, N_ACTIONS)
        self.v = nn.Linear(hp.hidden, 1)

    def forward(
        self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Logits (B, n, 5) and values (B, n)."""
        h = self.encoder(grid, vec)
        for layer in self.rounds:
            h = h + layer(h, adj)
        return self.pi(h), self.v(h)[..., 0]


class SharedPolicy:
    """Greedy actions of the shared policy; any n, m and map."""

    def __init__(self, net: ActorCritic) -> None:
        self.net = net.eval()
        self.device = module_device(net)  # observations go there; actions come back as NumPy

    def reset(self, batch_size: int) -> None:
        pass

    @torch.no_grad()
    def act(self, obs: Obs, state: State | None = None) -> np.ndarray:
        return self.net(*obs_tensors(obs, self.device))[0].argmax(dim=-1).cpu().numpy()


def load_policy(saved: dict[str, Any]) -> SharedPolicy:
    """On the CPU, wherever it was trained (the file holds CPU tensors)."""
    net = ActorCritic(TransferParams(**saved["hyperparameters"]))
    net.load_state_dict(saved["state_dict"])
    return SharedPolicy(net)


class Rollout:
    """One rollout of T vector steps of B environments, copied out of the world's arrays; kept on
    the training device, where the update reads it."""

    def __init__(
        self, spec: ScenarioSpec, steps: int, n_envs: int, device: torch.device | None = None
    ) -> None:
        t, b, n = steps, n_envs, spec.n_agents
        at = device or torch.device("cpu")
        self.grid = torch.zeros(t, b, n, N_CHANNELS, GRID, GRID, device=at)
        self.vec = torch.zeros(t, b, n, N_VECTOR, device=at)
        self.adj = torch.zeros(t, b, n, n, dtype=torch.bool, device=at)
        self.actions = torch.zeros(t, b, n, dtype=torch.long, device=at)
        self.logp = torch.zeros(t, b, n, device=at)
        self.values = torch.zeros(t, b, n, device=at)
        self.rewards = torch.zeros(t, b, n, device=at)
        self.done = torch.zeros(t, b, device=at)

    def flat(self, advantages: torch.Tensor, returns: torch.Tensor) -> list[torch.Tensor]:
        rows = self.grid.shape[0] * self.grid.shape[1]
        parts = [self.grid, self.vec, self.adj, self.actions, self.logp, advantages, returns]
        return [p.reshape(rows, *p.shape[2:]) for p in parts]


def gae(
    rollout: Rollout, last_value: torch.Tensor, gamma: float, lam: float
) -> tuple[torch.Tensor, torch.Tensor]:
    adv = torch.zeros_like(rollout.rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(rollout.rewards.shape[0])):
        nxt = last_value if t == rollout.rewards.shape[0] - 1 else rollout.values[t + 1]
        alive = (1.0 - rollout.done[t])[:, None]
        delta = rollout.rewards[t] + gamma * alive * nxt - rollout.values[t]
        running = delta + gamma * lam * alive * running
        adv[t] = running
    return adv, adv + rollout.values


def checkpoint_bound(spec: ScenarioSpec, hp: TransferParams) -> int:
    """The most bytes a checkpoint of this run takes: the network and the best curve point's
    weights, Adam's moments, the world and the tree (no replay: checkpoints fall between rollouts)."""
    net = ActorCritic(hp)
    return (
        2 * tensor_bytes(net) + adam_bytes(net) + world_bytes(spec, hp.n_envs) + CHECKPOINT_OVERHEAD
    )


def train(
    spec: ScenarioSpec,
    hp: TransferParams,
    budget: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint: Checkpoint | None = None,
    warm_start: dict[str, Any] | None = None,
    stop: StopRule | None = None,
    device: torch.device | None = None,
) -> TrainOutcome:
    device = device or torch.device("cpu")
    rng = seed_everything(seed)
    world = World(spec, hp.n_envs, seed=int(rng.integers(2**31)))
    # Drawn on the CPU whatever the device (the same seed, the same initial weights), then moved.
    with torch.device("cpu"):
        net = ActorCritic(hp)
    load_warm_start(net, warm_start, NAME)  # before the optimiser
    net = net.to(device)
    opt = torch.optim.Adam(net.parameters(), lr=hp.lr, eps=1e-5)
    loop = TrainingLoop(
        NAME,
        spec,
        budget,
        hp.n_envs,
        {"net": net, "opt": opt, "world": WorldState(world)},
        progress,
        checkpoint,
        weights=net.state_dict,
        keep_best=hp.keep_best,
        stop=stop,
        device=device,
    )
    if warm_start is not None:
        loop.recall(lambda: SharedPolicy(net))
    rollout = Rollout(spec, hp.rollout_steps, hp.n_envs, device)
    losses = {"policy_loss": float("nan"), "value_loss": float("nan"), "entropy": float("nan")}
    observed = obs_tensors(world.observe(), device)  # each observation goes to the device once
    step = 0
    while not loop.done:
        grid, vec, adj = observed
        with torch.no_grad():
            logits, value = net(grid, vec, adj)
            dist = Categorical(logits=logits)
            actions = dist.sample()
        rollout.grid[step], rollout.vec[step], rollout.adj[step] = grid, vec, adj  # copies
        rollout.actions[step], rollout.logp[step], rollout.values[step] = (
            actions,
            dist.log_prob(actions),
            value,
        )
        out = world.step(actions.cpu().numpy())
        rollout.rewards[step], rollout.done[step] = on_device(
            device, credited(out.reward, hp.credit), out.done.astype(np.float32)
        )
        observed = obs_tensors(out.obs, device)
        loop.env_steps += hp.n_envs
        step += 1
        # A rollout ends when full or when the budget is spent; checkpoints fall between rollouts.
        end = step == hp.rollout_steps or loop.done
        if end:
            with torch.no_grad():
                last_value = net(*observed)[1]
            losses = ppo_update(hp, net, opt, rollout, step, last_value)
            loop.updates += 1
            step = 0
        loop.tick(lambda: SharedPolicy(net), losses, can_checkpoint=end)
        net.train()
    return loop.outcome(hp, spec, net.state_dict())


def _truncate(rollout: Rollout, steps: int) -> Rollout:
    if steps == rollout.rewards.shape[0]:
        return rollout
    part = Rollout.__new__(Rollout)
    for key, value in vars(rollout).items():
        setattr(part, key, value[:steps])
    return part


def ppo_update(
    hp: TransferParams,
    net: ActorCritic,
    opt: torch.optim.Optimizer,
    full: Rollout,
    steps: int,
    last_value: torch.Tensor,
) -> dict[str, float]:
    rollout = _truncate(full, steps)
    adv, ret = gae(rollout, last_value, hp.gamma, hp.gae_lambda)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    grid, vec, adj, actions, old_logp, adv, ret = rollout.flat(adv, ret)
    rows = grid.shape[0]
    size = min(hp.batch_size, rows)
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0}
    count = 0
    for _ in range(hp.epochs):
        order = torch.randperm(rows, device=grid.device)
        for start in range(0, rows, size):
            idx = order[start : start + size]
            logits, value = net(grid[idx], vec[idx], adj[idx])
            dist = Categorical(logits=logits)
            ratio = torch.exp(dist.log_prob(actions[idx]) - old_logp[idx])
            surrogate = torch.min(
                ratio * adv[idx], ratio.clamp(1 - hp.clip, 1 + hp.clip) * adv[idx]
            )
            policy_loss = -surrogate.mean()
            value_loss = 0.5 * (value - ret[idx]).pow(2).mean()
            entropy = dist.entropy().mean()
            loss = policy_loss + hp.value_coef * value_loss - hp.entropy_coef * entropy
            optimise(opt, loss, net.parameters(), hp.grad_clip, "ppo_loss")
            stats["policy_loss"] += float(policy_loss.item())
            stats["value_loss"] += float(value_loss.item())
            stats["entropy"] += float(entropy.item())
            count += 1
    return {k: v / max(count, 1) for k, v in stats.items()}
