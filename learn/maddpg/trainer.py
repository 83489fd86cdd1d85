"""MADDPG (Lowe et al. 2017) for discrete actions, and the machinery R-MADDPG reuses.

Actors: a grid encoder shared by the agents and one output head per agent (decentralised: each
reads only its own observation). Critics: one centralised network over the global state and every
agent's one-hot action with one Q output per agent (agent i's critic is output i). Discrete
actions go through the straight-through Gumbel-softmax in the actor update, where agent i's own
action is replaced by its actor's sample and the others keep the replayed ones, as in the
reference code (openai/maddpg, `p_train`). Everything is written over sequences (L, b, ...): with
`recurrent=False` L is 1 and the memory is the identity (MADDPG); with a GRU it is R-MADDPG.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from learn.common import (
    CHECKPOINT_OVERHEAD,
    Checkpoint,
    ProgressFn,
    RngState,
    StopRule,
    TensorState,
    TrainingLoop,
    TrainOutcome,
    WorldState,
    adam_bytes,
    anneal_lr,
    explore_step,
    frozen_copy,
    linear_schedule,
    module_device,
    obs_tensors,
    on_device,
    optimise,
    seed_everything,
    soft_update,
    tensor_bytes,
    world_bytes,
)
from learn.maddpg.params import MaddpgParams
from learn.nets import AgentHeads, GridEncoder, Memory
from learn.replay import Replay, replay_capacity, row_bytes
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs, global_state, observe, state_dim
from sim.spec import ScenarioSpec
from sim.state import N_ACTIONS, State
from sim.world import World

NAME = "maddpg"


class Actors(nn.Module):
    def __init__(self, hp: MaddpgParams, n_agents: int, recurrent: bool) -> None:
        super().__init__()
        self.encoder = GridEncoder(
            N_CHANNELS, GRID, N_VECTOR, hp.channels, hp.hidden, conv_layers=hp.conv_layers
        )  # no CBAM
        self.memory = Memory(hp.hidden, recurrent)
        self.heads = AgentHeads(n_agents, hp.hidden, N_ACTIONS)

    def features(self, grid: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        return self.encoder(grid, vec)


class Critics(nn.Module):
    """Q_i(s, a_1..a_n) for every agent i at once: (..., n)."""

    def __init__(self, hp: MaddpgParams, spec: ScenarioSpec, recurrent: bool) -> None:
        super().__init__()
        n = spec.n_agents
        self.inp = nn.Sequential(
            nn.Linear(state_dim(spec) + n * N_ACTIONS, hp.hidden),
            nn.ReLU(),
            nn.Linear(hp.hidden, hp.hidden),
            nn.ReLU(),
        )
        self.memory = Memory(hp.hidden, recurrent)
        self.out = nn.Linear(hp.hidden, n)

    def features(self, gs: torch.Tensor, onehot: torch.Tensor) -> torch.Tensor:
        return self.inp(torch.cat([gs, onehot.flatten(-2)], dim=-1))


class ActorPolicy:
    """Greedy actions of the actors; keeps the GRU state between calls (reset at an episode start)."""

    def __init__(self, actors: Actors, n_agents: int) -> None:
        self.actors, self.n_agents = actors.eval(), n_agents
        self.device = module_device(actors)  # observations and the GRU state live there
        self.h: torch.Tensor | None = None

    def reset(self, batch_size: int) -> None:
        self.h = torch.zeros(batch_size, self.n_agents, self.actors.memory.dim, device=self.device)

    def logits(self, obs: Obs) -> torch.Tensor:
        grid, vec, _ = obs_tensors(obs, self.device)
        if grid.shape[1] != self.n_agents:
            raise ValueError(
                f"this policy's actors and critics are sized for n = {self.n_agents}, "
                f"got n = {grid.shape[1]}"
            )
        if self.h is None or self.h.shape[0] != grid.shape[0]:
            self.reset(grid.shape[0])
        assert self.h is not None  # reset set it
        self.h = self.actors.memory.step(self.actors.features(grid, vec), self.h)
        return self.actors.heads(self.h)

    @torch.no_grad()
    def act(self, obs: Obs, state: State | None = None) -> np.ndarray:
        return self.logits(obs).argmax(dim=-1).cpu().numpy()


def load_policy(
    saved: dict[str, Any], params: type = MaddpgParams, recurrent: bool = False
) -> ActorPolicy:
    """On the CPU, wherever it was trained (the file holds CPU tensors)."""
    n = saved["trained_on"]["n_agents"]
    actors = Actors(params(**saved["hyperparameters"]), n, recurrent)
    actors.load_state_dict(saved["state_dict"])
    return ActorPolicy(actors, n)


def checkpoint_bound(
    spec: ScenarioSpec, hp: MaddpgParams, recurrent: bool = False, seq_len: int = 1
) -> int:
    """The most bytes a checkpoint of this run takes: actors (with their targets and the best curve
    point's), critics (with their targets), Adam's moments of both, the full replay buffer, the
    world, the actors' hidden state and the tree."""
    actors, critics = Actors(hp, spec.n_agents, recurrent), Critics(hp, spec, recurrent)
    rows = replay_capacity([spec], hp.buffer_size, hp.n_envs, seq_len + 1)
    hidden = hp.n_envs * spec.n_agents * hp.hidden * 4
    weights = 3 * tensor_bytes(actors) + 2 * tensor_bytes(critics)
    data = rows * row_bytes(spec) + world_bytes(spec, hp.n_envs) + hidden
    return weights + adam_bytes(actors) + adam_bytes(critics) + data + CHECKPOINT_OVERHEAD


def train(
    spec: ScenarioSpec,
    hp: MaddpgParams,
    budget: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint: Checkpoint | None = None,
    name: str = NAME,
    recurrent: bool = False,
    seq_len: int = 1,
    stop: StopRule | None = None,
    device: torch.device | None = None,
) -> TrainOutcome:
    device = device or torch.device("cpu")
    rng = seed_everything(seed)
    n = spec.n_agents
    world = World(spec, hp.n_envs, seed=int(rng.integers(2**31)))
    # Drawn on the CPU whatever the device (the same seed, the same initial weights), then moved.
    with torch.device("cpu"):
        actors, critics = Actors(hp, n, recurrent), Critics(hp, spec, recurrent)
    actors, critics = actors.to(device), critics.to(device)
    target_actors, target_critics = frozen_copy(actors), frozen_copy(critics)
    actor_opt = torch.optim.Adam(actors.parameters(), lr=hp.actor_lr)
    critic_opt = torch.optim.Adam(critics.parameters(), lr=hp.lr)
    # Whole vector steps per block, so that a replayed sequence of one environment is a stride;
    # capped in bytes for large teams (learn.replay.REPLAY_LIMIT).
    replay = Replay(
        spec,
        replay_capacity([spec], hp.buffer_size, hp.n_envs, seq_len + 1),
        np.random.default_rng([seed, 0x5A]),
    )
    explore = np.random.default_rng([seed, 0xE5])
    hidden = TensorState(torch.zeros(hp.n_envs, n, hp.hidden, device=device))
    loop = TrainingLoop(
        name,
        spec,
        budget,
        hp.n_envs,
        {
            "actors": actors,
            "critics": critics,
            "target_actors": target_actors,
            "target_critics": target_critics,
            "actor_opt": actor_opt,
            "critic_opt": critic_opt,
            "replay": replay,
            "world": WorldState(world),
            "explore": RngState(explore),
            "hidden": hidden,
        },
        progress,
        checkpoint,
        weights=actors.state_dict,
        keep_best=hp.keep_best,
        stop=stop,
        device=device,
    )

    losses = {"critic_loss": float("nan"), "actor_loss": float("nan")}
    obs = world.observe()
    while not loop.done:
        eps = linear_schedule(hp.eps_start, hp.eps_end, hp.eps_fraction, loop.env_steps / budget)
        with torch.no_grad():
            grid, vec, _ = obs_tensors(obs, device)  # once per step
            (start,) = on_device(device, world.state.t == 0)
            start = start[:, None, None]
            hidden.value = actors.memory.step(
                actors.features(grid, vec), hidden.value.masked_fill(start, 0.0)
            )
            logits = actors.heads(hidden.value)
            sampled = (
                (logits - torch.log(-torch.log(torch.rand_like(logits))))
                .argmax(dim=-1)
                .cpu()
                .numpy()
            )  # Gumbel-max, drawn on the device
        obs = explore_step(world, replay, explore, sampled, eps, hp.credit)
        loop.env_steps += hp.n_envs

        vstep = loop.env_steps // hp.n_envs
        if (
            loop.env_steps >= hp.learning_starts
            and replay.size >= max(hp.batch_size, (seq_len + 1) * hp.n_envs)
            and vstep % hp.train_every == 0
        ):
            batch = replay.sample_sequences(max(hp.batch_size // seq_len, 1), seq_len, hp.n_envs)
            anneal_lr(hp.lr_final, loop.env_steps / budget, actor_opt, critic_opt)
            losses = update(
                spec,
                hp,
                batch,
                actors,
                critics,
                target_actors,
                target_critics,
                actor_opt,
                critic_opt,
                device,
            )
            loop.updates += 1
        loop.tick(lambda: ActorPolicy(actors, n), {"epsilon": eps, **losses})
        actors.train()
    return loop.outcome(hp, spec, actors.state_dict())


def _onehot(actions: torch.Tensor) -> torch.Tensor:
    return F.one_hot(actions, N_ACTIONS).float()


def update(
    spec: ScenarioSpec,
    hp: MaddpgParams,
    batch: tuple[State, np.ndarray, np.ndarray, np.ndarray, State],
    actors: Actors,
    critics: Critics,
    target_actors: Actors,
    target_critics: Critics,
    actor_opt: torch.optim.Optimizer,
    critic_opt: torch.optim.Optimizer,
    device: torch.device | None = None,
) -> dict[str, float]:
    """One critic and one actor step on replayed sequences (L, b) (L = 1 for MADDPG). The batch
    goes to `device` once (observations, global states, actions, rewards, flags); the targets
    and both steps are computed there."""
    now, actions, reward, terminated, nxt = batch
    seq, b, n = actions.shape
    lead = (seq, b)

    def local(states: State) -> tuple[torch.Tensor, torch.Tensor]:
        grid, vec, _ = obs_tensors(observe(spec, states), device)
        return grid.reshape(*lead, *grid.shape[1:]), vec.reshape(*lead, *vec.shape[1:])

    grid, vec = local(now)
    next_grid, next_vec = local(nxt)
    gs, next_gs, first, taken, paid, alive_flags = on_device(
        device,
        global_state(spec, now),
        global_state(spec, nxt),
        now.t == 0,
        actions,
        reward,
        ~terminated,
    )
    gs, next_gs = gs.reshape(*lead, -1), next_gs.reshape(*lead, -1)
    starts = first.reshape(lead)  # a replayed episode start: the GRUs begin at zero
    a_taken = _onehot(taken)  # (L, b, n, 5)

    with torch.no_grad():
        # Target: the target actors' greedy actions at s', their and the critic's GRU states carried
        # along the replayed sequence and then stepped once on s'.
        h_act, _ = target_actors.memory.scan(target_actors.features(grid, vec), starts)
        next_logits = target_actors.heads(
            target_actors.memory.step(target_actors.features(next_grid, next_vec), h_act)
        )
        next_a = _onehot(next_logits.argmax(dim=-1))
        hq, _ = target_critics.memory.scan(target_critics.features(gs, a_taken), starts)
        q_next = target_critics.out(
            target_critics.memory.step(target_critics.features(next_gs, next_a), hq)
        )
        alive = alive_flags.float().reshape(*lead, 1)
        y = paid.reshape(*lead, n) + hp.gamma * alive * q_next

    outs, h_before = critics.memory.scan(critics.features(gs, a_taken), starts)
    critic_loss = F.mse_loss(critics.out(outs), y)
    critic_value = optimise(
        critic_opt, critic_loss, critics.parameters(), hp.grad_clip, "critic_loss"
    )

    # Actor i's step: its own action from its actor (straight-through Gumbel-softmax), the others'
    # as replayed; all n variants at once on a new axis.
    h_pi, _ = actors.memory.scan(actors.features(grid, vec), starts)
    logits = actors.heads(h_pi)  # (L, b, n, 5)
    soft = F.gumbel_softmax(logits, tau=hp.gumbel_temperature, hard=True)
    eye = torch.eye(n, device=a_taken.device)[:, :, None]  # (variant i, agent j, 1)
    a_var = eye * soft[:, :, None] + (1 - eye) * a_taken[:, :, None]  # (L, b, i, n, 5)
    gs_var = gs[:, :, None].expand(*lead, n, gs.shape[-1])
    h_var = h_before.detach()[:, :, None].expand(*lead, n, h_before.shape[-1])
    q_var = critics.out(critics.memory.step(critics.features(gs_var, a_var), h_var))  # (L, b, i, n)
    q_own = q_var.diagonal(dim1=-2, dim2=-1)  # (L, b, n): Q_i with agent i's action replaced
    actor_loss = -q_own.mean() + hp.logit_reg * (logits**2).mean()
    actor_value = optimise(actor_opt, actor_loss, actors.parameters(), hp.grad_clip, "actor_loss")
    critic_opt.zero_grad(set_to_none=True)  # the actor's backward left gradients on the critics

    soft_update(actors, target_actors, hp.tau)
    soft_update(critics, target_critics, hp.tau)
    return {"critic_loss": critic_value, "actor_loss": actor_value}
