"""Network blocks shared by the learners: CBAM, the grid encoder and graph attention.

CBAM follows Woo et al. 2018 (official code Jongchan/attention-module, MODELS/cbam.py): channel
attention from average- and max-pooled descriptors through one shared MLP, then spatial attention
from a k x k convolution over the channel-wise max and mean. Graph attention follows DGN (Jiang et
al. 2020): multi-head dot-product attention over the neighbours, masked, scaled by 1/sqrt(d).
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


def pool_max(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Max over `dim`, kept. The same values either way; without autograd amax() is 3 to 4 times
    faster than max(), whose indices it need not compute, and with autograd max() is faster,
    since amax()'s backward spreads over ties with an extra comparison pass (either gives a
    subgradient). Three of the four forward passes of a DQN update need no gradient."""
    if torch.is_grad_enabled() and x.requires_grad:
        return x.max(dim=dim, keepdim=True)[0]
    return x.amax(dim=dim, keepdim=True)


class ChannelAttention(nn.Module):
    def __init__(self, channels: int, reduction: int) -> None:
        super().__init__()
        hidden = max(channels // reduction, 1)  # at least one hidden unit (CBAM reference)
        self.mlp = nn.Sequential(
            nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, channels)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Both descriptors through the shared MLP in one call.
        flat = x.flatten(2)
        # chunk(2), not split(batch): a trace (the ONNX export) keeps it symbolic in the batch.
        avg, mx = self.mlp(torch.cat([flat.mean(dim=-1), pool_max(flat, -1)[..., 0]])).chunk(2)
        return torch.sigmoid(avg + mx)[:, :, None, None]


class SpatialAttention(nn.Module):
    """A k x k convolution (padding k // 2, no bias) from the channel-wise max and mean to one map.

    On our 9 x 9 maps the convolution is computed as the one dense (2HW -> HW) matrix it is, made
    from the same k x k weights by a fixed gather: the same function and parameters as Conv2d
    (`self.conv` holds them), at matrix-multiply speed; oneDNN's backward of a 2 -> 1 channel
    convolution was the slowest op of the whole update (docs/benchmarks.md).
    """

    def __init__(self, kernel: int = 7, batchnorm: bool = False) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, kernel, padding=kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(1) if batchnorm else nn.Identity()
        # Kept per map size and device: made once on the CPU, copied once to the weights' device.
        self._gather: dict[tuple[int, int, torch.device], torch.Tensor] = {}

    def gather(self, h: int, w: int, device: torch.device | None = None) -> torch.Tensor:
        """(HW, 2HW) positions in the flattened weights (plus a last zero slot) of every entry,
        on `device` (None: the CPU)."""
        device = torch.device("cpu") if device is None else device
        key = (h, w, device)
        if key not in self._gather:
            k = self.conv.kernel_size[0]
            p = k // 2
            oy, ox, c, ky, kx = torch.meshgrid(
                torch.arange(h, device="cpu"),
                torch.arange(w, device="cpu"),
                torch.arange(2, device="cpu"),
                torch.arange(k, device="cpu"),
                torch.arange(k, device="cpu"),
                indexing="ij",
            )
            iy, ix = oy + ky - p, ox + kx - p
            inside = (iy >= 0) & (iy < h) & (ix >= 0) & (ix < w)
            rows = (oy * w + ox)[inside]
            cols = (c * h * w + iy * w + ix)[inside]
            index = torch.full((h * w, 2 * h * w), 2 * k * k, dtype=torch.long, device="cpu")
            index[rows, cols] = (c * k * k + ky * k + kx)[inside]
            self._gather[key] = index.to(device)
        return self._gather[key]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        pooled = torch.cat([pool_max(x, 1), x.mean(dim=1, keepdim=True)], dim=1)
        weights = torch.cat([self.conv.weight.flatten(), self.conv.weight.new_zeros(1)])
        dense = weights[self.gather(h, w, weights.device)]  # (HW, 2HW)
        return torch.sigmoid(self.bn((pooled.flatten(1) @ dense.t()).view(n, 1, h, w)))


class CBAM(nn.Module):
    """Channel attention, then spatial attention (the order Woo et al. found best)."""

    def __init__(
        self, channels: int, reduction: int, kernel: int = 7, batchnorm: bool = False
    ) -> None:
        super().__init__()
        self.channel = ChannelAttention(channels, reduction)
        self.spatial = SpatialAttention(kernel, batchnorm)
        self.last_spatial: torch.Tensor | None = None  # (N, 1, H, W), kept for the dashboard

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x * self.channel(x)
        s = self.spatial(x)
        self.last_spatial = s.detach()
        return x * s


class GridEncoder(nn.Module):
    """Per-agent embedding from the C x G x G grid and the small vector part."""

    def __init__(
        self,
        in_channels: int,
        grid: int,
        n_vector: int,
        channels: int,
        hidden: int,
        *,
        use_cbam: bool = False,
        reduction: int = 8,
        spatial_kernel: int = 7,
        cbam_batchnorm: bool = False,
        conv_layers: int = 1,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(conv_layers):
            layers += [
                nn.Conv2d(in_channels if i == 0 else channels, channels, 3, padding=1),
                nn.ReLU(),
            ]
        self.conv = nn.Sequential(*layers)
        # With no full-resolution convolution, CBAM weighs the observation's own channels and cells
        # (the paper: "a CBAM module is added to the state representation").
        width = channels if conv_layers else in_channels
        self.cbam = CBAM(width, reduction, spatial_kernel, cbam_batchnorm) if use_cbam else None
        self.down = nn.Sequential(nn.Conv2d(width, channels, 3, stride=2, padding=1), nn.ReLU())
        side = (grid + 1) // 2
        self.vec = nn.Sequential(nn.Linear(n_vector, hidden // 2), nn.ReLU())
        self.out = nn.Sequential(nn.Linear(channels * side * side + hidden // 2, hidden), nn.ReLU())

    def forward(self, grid: torch.Tensor, vec: torch.Tensor) -> torch.Tensor:
        lead = grid.shape[:-3]
        x = self.conv(grid.reshape(-1, *grid.shape[-3:]))
        if self.cbam is not None:
            x = self.cbam(x)
        x = self.down(x).flatten(1)
        v = self.vec(vec.reshape(-1, vec.shape[-1]))
        return self.out(torch.cat([x, v], dim=1)).reshape(*lead, -1)

    def spatial_attention(self) -> torch.Tensor | None:
        return None if self.cbam is None else self.cbam.last_spatial


class GraphAttention(nn.Module):
    """One DGN relation layer: masked multi-head attention over neighbours, then a dense layer."""

    def __init__(self, dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.qkv = nn.Linear(dim, 3 * heads * head_dim, bias=False)
        self.out = nn.Sequential(nn.Linear(heads * head_dim, dim), nn.ReLU())

    def forward(self, h: torch.Tensor, adj: torch.Tensor) -> torch.Tensor:
        """h (B, n, D); adj (B, n, n) bool with self-loops; returns (B, n, D)."""
        b, n, _ = h.shape
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, self.head_dim).unbind(dim=2)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, H, n, d)
        scores = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim)
        scores = scores.masked_fill(~adj[:, None], float("-inf"))
        att = torch.softmax(scores, dim=-1)
        mixed = (att @ v).transpose(1, 2).reshape(b, n, self.heads * self.head_dim)
        return self.out(mixed)


class AgentHeads(nn.Module):
    """One linear layer per agent, applied to all agents at once: (..., n, D) -> (..., n, out)."""

    def __init__(self, n_agents: int, dim: int, out: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n_agents, dim, out))
        self.bias = nn.Parameter(torch.zeros(n_agents, out))
        bound = 1 / math.sqrt(dim)  # nn.Linear's default initialisation
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...nd,ndo->...no", x, self.weight) + self.bias


class Memory(nn.Module):
    """A GRU over time (R-MADDPG) or the identity (MADDPG), on features shaped (..., D)."""

    def __init__(self, dim: int, recurrent: bool) -> None:
        super().__init__()
        self.dim = dim
        self.cell = nn.GRUCell(dim, dim) if recurrent else None

    def step(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        if self.cell is None:
            return x
        return self.cell(x.reshape(-1, self.dim), h.reshape(-1, self.dim)).reshape(x.shape)

    def scan(self, x: torch.Tensor, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (L, b, ..., D), starts (L, b) bool: where a sequence starts an episode (state zeroed).
        Returns the outputs after each step and the state entering each step, both like x."""
        if self.cell is None:
            return x, torch.zeros_like(x)
        mask = starts.reshape(*starts.shape, *([1] * (x.dim() - 2)))
        h = torch.zeros_like(x[0])
        outs, ins = [], []
        for t in range(x.shape[0]):
            h = h.masked_fill(mask[t], 0.0)
            ins.append(h)
            h = self.step(x[t], h)
            outs.append(h)
        return torch.stack(outs), torch.stack(ins)


def huber(
    pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean Huber loss; `weights` (broadcast over the elements) weigh each one (prioritised replay)."""
    if weights is None:
        return F.smooth_l1_loss(pred, target)
    return (F.smooth_l1_loss(pred, target, reduction="none") * weights).mean()
