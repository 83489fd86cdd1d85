"""CRL-CBAM's exported graph: its Q-network as it is called (learn/contract.py)."""

from __future__ import annotations

import torch
from torch import nn

from learn.contract import OBSERVATION, Q_VALUES, Graph
from learn.crl_cbam.trainer import QPolicy


class _QValues(nn.Module):
    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, grid: torch.Tensor, vec: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        return self.net(grid, vec, adj)


def graph(policy: QPolicy) -> Graph:
    """On the CPU (a copy of a network that is elsewhere), as the exported file runs."""
    return Graph(_QValues(policy.net), OBSERVATION, (Q_VALUES,))
