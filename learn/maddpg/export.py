"""MADDPG's exported graph: the decentralised actors, one head per agent of the training team
(learn/contract.py)."""

from __future__ import annotations

import torch
from torch import nn

from learn.contract import LOGITS, OBSERVATION, Graph
from learn.maddpg.trainer import ActorPolicy, Actors


class _Actors(nn.Module):
    """Each agent's head over its own observation. adj is taken (and ignored) so every exported
    model has the same inputs."""

    def __init__(self, actors: Actors) -> None:
        super().__init__()
        self.actors = actors

    def forward(self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        return self.actors.heads(self.actors.features(grid, vec)) + 0.0 * adj[..., :1].to(
            grid.dtype
        )


def graph(policy: ActorPolicy) -> Graph:
    """On the CPU (a copy of actors that are elsewhere), as the exported file runs."""
    return Graph(_Actors(policy.actors), OBSERVATION, (LOGITS,), fixed_n=policy.n_agents)
