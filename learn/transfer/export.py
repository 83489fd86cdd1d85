"""TRANSFER's exported graph: the shared actor-critic, logits and the state value
(learn/contract.py)."""

from __future__ import annotations

import torch
from torch import nn

from learn.contract import LOGITS, OBSERVATION, VALUES, Graph
from learn.transfer.trainer import SharedPolicy


class _ActorCritic(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(
        self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.net(grid, vec, adj)


def graph(policy: SharedPolicy) -> Graph:
    """On the CPU (a copy of a network that is elsewhere), as the exported file runs."""
    return Graph(_ActorCritic(policy.net), OBSERVATION, (LOGITS, VALUES))
