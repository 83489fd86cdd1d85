"""CRL-CBAM: the paper's learning network (sections 3.2 and 4).

One Q-network shared by all agents: a CNN with CBAM on each agent's egocentric grid, DGN-style
graph attention over the neighbours within the communication radius, and a Q head over the five
actions reading the embedding and every relation layer. Trained by DQN with experience replay, a
soft-updated target network, double-Q targets and a linear epsilon schedule; the trained policy
has the target network's weights, an average of the online ones (`policy_weights`).
`use_cbam=False` and `use_comm=False` give the ablations.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from learn.common import (
    CHECKPOINT_OVERHEAD,
    Checkpoint,
    ProgressFn,
    RngState,
    StopRule,
    TrainingLoop,
    TrainOutcome,
    WorldState,
    adam_bytes,
    anneal_lr,
    explore_step,
    frozen_copy,
    linear_schedule,
    load_warm_start,
    module_device,
    obs_tensors,
    on_device,
    optimise,
    seed_everything,
    soft_update,
    tensor_bytes,
    world_bytes,
)
from learn.crl_cbam.params import CrlCbamParams
from learn.nets import GraphAttention, GridEncoder, huber
from learn.replay import Replay, replay_capacity, row_bytes
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs, observe
from sim.spec import ScenarioSpec, other_team
from sim.state import N_ACTIONS, State
from sim.world import World

NAME = "crl_cbam"


class QNetwork(nn.Module):
    def __init__(self, hp: CrlCbamParams) -> None:
        super().__init__()
        self.encoder = GridEncoder(
            N_CHANNELS,
            GRID,
            N_VECTOR,
            hp.channels,
            hp.hidden,
            use_cbam=hp.use_cbam,
            reduction=hp.reduction,
            spatial_kernel=hp.spatial_kernel,
            cbam_batchnorm=hp.cbam_batchnorm,
            conv_layers=hp.conv_layers,
        )
        layers = hp.relation_layers if hp.use_comm else 0
        self.relations = nn.ModuleList(
            GraphAttention(hp.hidden, hp.heads, hp.head_dim) for _ in range(layers)
        )
        # DGN: the Q head reads the embedding and every relation layer, concatenated.
        self.head = nn.Linear(hp.hidden * (1 + layers), N_ACTIONS)
        # Dueling: the value learns what every action shares (here, the team's time to success), so
        # the head's own output only has to learn how the actions differ.
        self.value = nn.Linear(hp.hidden * (1 + layers), 1) if hp.dueling else None

    def features(self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """What the Q head reads: the embedding and every relation layer, concatenated."""
        h = self.encoder(grid, vec)  # (B, n, D)
        feats = [h]
        for layer in self.relations:
            h = layer(h, adj)
            feats.append(h)
        return torch.cat(feats, dim=-1)

    def forward(self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        x = self.features(grid, vec, adj)
        q = self.head(x)  # (B, n, 5)
        if self.value is not None:
            q = self.value(x) + q - q.mean(dim=-1, keepdim=True)
        return q


class QPolicy:
    """Greedy actions of a Q-network; any n, m and map (the observation's shape is fixed)."""

    def __init__(self, net: QNetwork) -> None:
        self.net = net.eval()
        self.device = module_device(net)  # observations go there; actions come back as NumPy

    def reset(self, batch_size: int) -> None:
        pass

    @torch.no_grad()
    def q_values(self, obs: Obs) -> torch.Tensor:
        return self.net(*obs_tensors(obs, self.device))

    def act(self, obs: Obs, state: State | None = None) -> np.ndarray:
        return self.q_values(obs).argmax(dim=-1).cpu().numpy()

    @torch.no_grad()
    def spatial_attention(self, obs: Obs) -> np.ndarray | None:
        """(B, n, G, G) CBAM spatial attention of each agent at this step, in [0, 1]."""
        self.q_values(obs)
        return self.last_spatial_attention(obs)

    def last_spatial_attention(self, obs: Obs) -> np.ndarray | None:
        """The attention the last forward pass (an `act` on `obs`) left behind: no second pass."""
        att = self.net.encoder.spatial_attention()
        if att is None:
            return None
        b, n = obs.vec.shape[:2]
        return att.reshape(b, n, *att.shape[-2:]).cpu().numpy()


def load_policy(saved: dict[str, Any]) -> QPolicy:
    """On the CPU, wherever it was trained (the file holds CPU tensors)."""
    net = QNetwork(CrlCbamParams(**saved["hyperparameters"]))
    net.load_state_dict(saved["state_dict"])
    return QPolicy(net)


def _teams(spec: ScenarioSpec, hp: CrlCbamParams) -> list[ScenarioSpec]:
    return [spec, *([other_team(spec, hp.extra_team, "extra_team")] if hp.extra_team else [])]


def checkpoint_bound(spec: ScenarioSpec, hp: CrlCbamParams) -> int:
    """The most bytes a checkpoint of this run takes: the network, its target and the best curve
    point's weights, Adam's moments, each team's full replay buffer and world, and the tree."""
    specs = _teams(spec, hp)
    rows = replay_capacity(specs, hp.buffer_size, hp.n_envs, hp.n_step + 1)
    net = QNetwork(hp)
    data = sum(rows * row_bytes(s) + world_bytes(s, hp.n_envs) for s in specs)
    return 3 * tensor_bytes(net) + adam_bytes(net) + data + CHECKPOINT_OVERHEAD


def train(
    spec: ScenarioSpec,
    hp: CrlCbamParams,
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
    # The scenario's own team first, then the extra team (hp.extra_team), each in its own world and
    # replay buffer: a policy that has met a fuller ring transfers to larger teams (docs/decisions.md,
    # "Training beside a larger team"). Without one, this is the single-team loop exactly.
    specs = _teams(spec, hp)
    worlds = [World(s, hp.n_envs, seed=int(rng.integers(2**31))) for s in specs]
    # Drawn on the CPU whatever the device (the same seed, the same initial weights), then moved:
    # the target copy, the optimiser's state and every update live on `device`.
    with torch.device("cpu"):
        net = QNetwork(hp)
    load_warm_start(net, warm_start, NAME)  # before the target copy and the optimiser
    net = net.to(device)
    target = frozen_copy(net)
    # A run that starts from a policy fine-tunes it: less exploration, smaller steps.
    lr, eps_start = (hp.lr, hp.eps_start) if warm_start is None else (hp.warm_lr, hp.warm_eps_start)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    # Whole vector steps per block, so that an environment's next steps are a stride (n-step
    # returns); capped in bytes for large teams (learn.replay.REPLAY_LIMIT).
    capacity = replay_capacity(specs, hp.buffer_size, hp.n_envs, hp.n_step + 1)
    replays = [
        Replay(s, capacity, np.random.default_rng([seed, 0x5A, *([i] if i else [])]))
        for i, s in enumerate(specs)
    ]
    explore = np.random.default_rng([seed, 0xE5])
    # The target network is an exponential average of the online weights: its greedy policy swings
    # less between updates than the online one's (docs/decisions.md, "The policy's weights").
    acting = target if hp.policy_weights == "target" else net
    objects: dict[str, Any] = {
        "net": net,
        "target": target,
        "opt": opt,
        "replay": replays[0],
        "world": WorldState(worlds[0]),
        "explore": RngState(explore),
    }
    for s, w, r in zip(specs[1:], worlds[1:], replays[1:]):
        objects.update({f"replay_n{s.n_agents}": r, f"world_n{s.n_agents}": WorldState(w)})
    step = hp.n_envs * len(specs)  # env steps per vector step, counted over every team
    loop = TrainingLoop(
        NAME,
        spec,
        budget,
        step,
        objects,
        progress,
        checkpoint,
        weights=acting.state_dict,
        keep_best=hp.keep_best,
        stop=stop,
        device=device,
    )
    if warm_start is not None:
        loop.recall(lambda: QPolicy(acting))

    loss_value = float("nan")
    obs = [w.observe() for w in worlds]
    while not loop.done:
        eps = linear_schedule(eps_start, hp.eps_end, hp.eps_fraction, loop.env_steps / budget)
        for i, (world, replay) in enumerate(zip(worlds, replays)):
            with torch.no_grad():  # the observation goes to the device once per step
                greedy = net(*obs_tensors(obs[i], device)).argmax(dim=-1).cpu().numpy()
            obs[i] = explore_step(world, replay, explore, greedy, eps, hp.credit)
        loop.env_steps += step

        vstep = loop.env_steps // step
        if (
            loop.env_steps >= hp.learning_starts
            and replays[0].size >= max(hp.batch_size, hp.n_step * hp.n_envs)
            and vstep % hp.train_every == 0
        ):
            anneal_lr(hp.lr_final, loop.env_steps / budget, opt)
            for s, replay in zip(specs, replays):  # one update per team: the defaults' ratio
                loss_value = _update(
                    s, hp, net, target, opt, replay, loop.env_steps / budget, device
                )
                loop.updates += 1
        loop.tick(lambda: QPolicy(acting), {"epsilon": eps, "loss": loss_value})
        net.train()
    return loop.outcome(hp, spec, acting.state_dict())


def _update(
    spec: ScenarioSpec,
    hp: CrlCbamParams,
    net: QNetwork,
    target: QNetwork,
    opt: torch.optim.Optimizer,
    replay: Replay,
    progress: float,
    device: torch.device,
) -> float:
    """One DQN step on a batch replayed from NumPy states: the batch's observations, actions,
    returns and discounts go to `device` once, and the target is computed there."""
    rows = weights = None
    if hp.n_step > 1:
        now, actions, reward, discount, nxt = replay.sample_nstep(
            hp.batch_size, hp.n_step, hp.gamma, hp.n_envs, spec.max_steps
        )
    else:
        if hp.prioritised > 0:  # importance weights anneal from 0.4 to 1 over the budget
            beta = 0.4 + 0.6 * min(progress, 1.0)
            rows, weights, batch = replay.sample_prioritised(hp.batch_size, beta)
        else:
            batch = replay.sample(hp.batch_size)
        now, actions, reward, terminated, nxt = batch
        discount = hp.gamma * (~terminated).astype(np.float32)
    taken, returns, discounts = on_device(device, actions, reward, discount)
    now_obs = obs_tensors(observe(spec, now), device)
    q = net(*now_obs)  # (b, n, 5)
    q_taken = q.gather(-1, taken[..., None])[..., 0]
    with torch.no_grad():
        next_obs = obs_tensors(observe(spec, nxt), device)
        q_next_target = target(*next_obs)
        if hp.double_q:
            best = net(*next_obs).argmax(dim=-1, keepdim=True)
        else:
            best = q_next_target.argmax(dim=-1, keepdim=True)
        q_next = q_next_target.gather(-1, best)[..., 0]
        y = returns + discounts[:, None] * q_next
        if hp.action_gap > 0:
            y = advantage_learning(y, target(*now_obs), taken, hp.action_gap)
    importance = None if weights is None else on_device(device, weights)[0][:, None]
    loss = huber(q_taken, y, importance)
    if rows is not None:
        replay.update_priorities(
            rows, (y - q_taken).detach().abs().amax(dim=-1).cpu().numpy(), hp.prioritised
        )
    value = optimise(opt, loss, net.parameters(), hp.grad_clip, "td_loss")
    soft_update(net, target, hp.tau)
    return value


def advantage_learning(
    y: torch.Tensor, q_now_target: torch.Tensor, actions: torch.Tensor, alpha: float
) -> torch.Tensor:
    """Bellemare et al. (2016): the target of a non-greedy action drops by alpha times its gap to
    the greedy action under the target network. The greedy action's target is unchanged, and the
    gaps between actions' values grow by about 1 / (1 - alpha). The diagnosed near misses stood
    still where the five actions' values lay within 0.02 of each other (docs/decisions.md)."""
    gap = q_now_target.amax(dim=-1) - q_now_target.gather(-1, actions[..., None])[..., 0]
    return y - alpha * gap
