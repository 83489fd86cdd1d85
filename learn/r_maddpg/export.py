"""R-MADDPG's exported graph: the actors for one step, the GRU state an explicit input and output
(learn/contract.py)."""

from __future__ import annotations

import torch
from torch import nn

from learn.contract import LOGITS, OBSERVATION, STATE_IN, STATE_OUT, Graph
from learn.maddpg.trainer import ActorPolicy, Actors


class _RecurrentActors(nn.Module):
    def __init__(self, actors: Actors) -> None:
        super().__init__()
        self.actors = actors

    def forward(
        self,
        grid: torch.Tensor,
        vec: torch.Tensor,
        adj: torch.Tensor,
        h: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        h_out = self.actors.memory.step(self.actors.features(grid, vec), h)
        return self.actors.heads(h_out) + 0.0 * adj[..., :1].to(grid.dtype), h_out


def graph(policy: ActorPolicy) -> Graph:
    """On the CPU (a copy of actors that are elsewhere), as the exported file runs."""
    actors = policy.actors
    return Graph(
        _RecurrentActors(actors),
        (*OBSERVATION, STATE_IN),
        (LOGITS, STATE_OUT),
        fixed_n=policy.n_agents,
        state_dim=actors.memory.dim,
    )
