"""CRL-CBAM: the paper's learning network (sections 3.2 and 4).

One Q-network shared by all agents: a CNN with CBAM on each agent's egocentric grid, DGN-style
graph attention over the neighbours within the communication radius, and a Q head over the five
actions reading the embedding and every relation layer. Trained by DQN with experience replay, a
soft-updated target network, double-Q targets and a linear epsilon schedule. `use_cbam=False` and
`use_comm=False` give the ablations.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from app.registry import CrlCbamParams
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs, observe
from sim.spec import ScenarioSpec
from sim.state import N_ACTIONS, State
from sim.world import World
from worker.algorithms.common import (
    CHECKPOINT_FORMAT,
    Checkpoint,
    Clock,
    Curve,
    Progress,
    ProgressFn,
    TrainOutcome,
    check_finite,
    checkpoint_interval,
    dumps,
    linear_schedule,
    loads,
    obs_tensors,
    policy_blob,
    seed_everything,
)
from worker.algorithms.nets import GraphAttention, GridEncoder, huber
from worker.algorithms.replay import Replay

NAME = "crl_cbam"


class QNetwork(nn.Module):
    def __init__(self, hp: CrlCbamParams) -> None:
        super().__init__()
        self.encoder = GridEncoder(
            N_CHANNELS, GRID, N_VECTOR, hp.channels, hp.hidden, hp.use_cbam, hp.reduction,
            hp.spatial_kernel, hp.cbam_batchnorm, hp.conv_layers,
        )
        layers = hp.relation_layers if hp.use_comm else 0
        self.relations = nn.ModuleList(GraphAttention(hp.hidden, hp.heads, hp.head_dim) for _ in range(layers))
        # DGN: the Q head reads the embedding and every relation layer, concatenated.
        self.head = nn.Linear(hp.hidden * (1 + layers), N_ACTIONS)

    def forward(self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        h = self.encoder(grid, vec)  # (B, n, D)
        feats = [h]
        for layer in self.relations:
            h = layer(h, adj)
            feats.append(h)
        return self.head(torch.cat(feats, dim=-1))  # (B, n, 5)


class QPolicy:
    """Greedy actions of a Q-network; any n, m and map (the observation's shape is fixed)."""

    def __init__(self, net: QNetwork) -> None:
        self.net = net.eval()

    def reset(self, batch_size: int) -> None:
        pass

    @torch.no_grad()
    def q_values(self, obs: Obs) -> torch.Tensor:
        return self.net(*obs_tensors(obs))

    def act(self, obs: Obs, state: State | None = None) -> np.ndarray:
        return self.q_values(obs).argmax(dim=-1).numpy()

    @torch.no_grad()
    def spatial_attention(self, obs: Obs) -> np.ndarray | None:
        """(B, n, G, G) CBAM spatial attention of each agent at this step, in [0, 1]."""
        self.q_values(obs)
        att = self.net.encoder.spatial_attention()
        if att is None:
            return None
        b, n = obs.vec.shape[:2]
        return att.reshape(b, n, *att.shape[-2:]).numpy()


def load_policy(saved: dict[str, Any]) -> QPolicy:
    net = QNetwork(CrlCbamParams(**saved["hyperparameters"]))
    net.load_state_dict(saved["state_dict"])
    return QPolicy(net)


def train(
    spec: ScenarioSpec,
    hp: CrlCbamParams,
    budget: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint: Checkpoint | None = None,
) -> TrainOutcome:
    rng = seed_everything(seed)
    world = World(spec, hp.n_envs, seed=int(rng.integers(2**31)))
    net = QNetwork(hp)
    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(net.parameters(), lr=hp.lr)
    replay = Replay(spec, hp.buffer_size, np.random.default_rng([seed, 0x5A])) 
    explore = np.random.default_rng([seed, 0xE5])
    curve = Curve(spec, budget, hp.n_envs)
    env_steps = updates = vstep = 0
    clock = Clock()
    resumed_from = 0

    saved = loads(blob) if checkpoint is not None and (blob := checkpoint.load()) else None
    if saved is not None:
        if saved.get("format") != CHECKPOINT_FORMAT or saved.get("algorithm") != NAME:
            raise ValueError("checkpoint is not a crl_cbam checkpoint")
        net.load_state_dict(saved["net"])
        target.load_state_dict(saved["target"])
        opt.load_state_dict(saved["opt"])
        replay.load_state_dict(saved["replay"])
        world.restore(saved["world"])
        explore.bit_generator.state = saved["explore"]
        torch.set_rng_state(saved["torch_rng"])
        curve.load_state_dict(saved["curve"])
        env_steps, updates, vstep = saved["env_steps"], saved["updates"], saved["vstep"]
        clock = Clock(saved["wall_s"])
        resumed_from = env_steps

    every = checkpoint_interval(budget, hp.n_envs)
    next_checkpoint = (env_steps // every + 1) * every
    loss_value = float("nan")
    obs = world.observe()
    while env_steps < budget:
        eps = linear_schedule(hp.eps_start, hp.eps_end, hp.eps_fraction, env_steps / budget)
        with torch.no_grad():
            greedy = net(*obs_tensors(obs)).argmax(dim=-1).numpy()
        random = explore.integers(0, N_ACTIONS, size=greedy.shape)
        actions = np.where(explore.random(greedy.shape) < eps, random, greedy)
        before = world.state
        out = world.step(actions)
        replay.add(before, actions, out.reward, out.terminated, out.final_state)
        obs = out.obs
        env_steps += hp.n_envs
        vstep += 1

        if env_steps >= hp.learning_starts and replay.size >= hp.batch_size and vstep % hp.train_every == 0:
            loss_value = _update(spec, hp, net, target, opt, replay)
            updates += 1

        point = curve.add(QPolicy(net), env_steps, updates, clock()) if curve.due(env_steps) else None
        net.train()
        if progress is not None:
            progress(Progress(env_steps, budget, updates, {"epsilon": eps, "loss": loss_value}, point))
        if checkpoint is not None and env_steps >= next_checkpoint and env_steps < budget:
            checkpoint.save(
                dumps(
                    {
                        "format": CHECKPOINT_FORMAT, "algorithm": NAME,
                        "net": net.state_dict(), "target": target.state_dict(), "opt": opt.state_dict(),
                        "replay": replay.state_dict(), "world": world.snapshot(),
                        "explore": explore.bit_generator.state, "torch_rng": torch.get_rng_state(),
                        "curve": curve.state_dict(), "env_steps": env_steps, "updates": updates,
                        "vstep": vstep, "wall_s": clock(),
                    }
                )
            )
            next_checkpoint += every

    blob = policy_blob(NAME, hp.model_dump(), spec, net.state_dict())
    return TrainOutcome(blob, env_steps, updates, clock(), curve.points, resumed_from)


def _update(spec: ScenarioSpec, hp: CrlCbamParams, net: QNetwork, target: QNetwork, opt: torch.optim.Optimizer, replay: Replay) -> float:
    now, actions, reward, terminated, nxt = replay.sample(hp.batch_size)
    q = net(*obs_tensors(observe(spec, now)))  # (b, n, 5)
    q_taken = q.gather(-1, torch.from_numpy(actions)[..., None])[..., 0]
    with torch.no_grad():
        next_obs = obs_tensors(observe(spec, nxt))
        q_next_target = target(*next_obs)
        if hp.double_q:
            best = net(*next_obs).argmax(dim=-1, keepdim=True)
        else:
            best = q_next_target.argmax(dim=-1, keepdim=True)
        q_next = q_next_target.gather(-1, best)[..., 0]
        alive = torch.from_numpy(~terminated).float()[:, None]
        y = torch.from_numpy(reward) + hp.gamma * alive * q_next
    loss = huber(q_taken, y)
    check_finite(loss, "td_loss")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(net.parameters(), hp.grad_clip)
    opt.step()
    with torch.no_grad():
        for p, tp in zip(net.parameters(), target.parameters()):
            tp.lerp_(p, hp.tau)
        for b, tb in zip(net.buffers(), target.buffers()):
            tb.copy_(b)
    return float(loss.item())
