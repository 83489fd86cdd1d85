"""The algorithm and hyperparameter base (A, Lambda) of the paper's memory module.

Each algorithm is a name, a pydantic model of its hyperparameters (type, bounds, default and a
docstring per field) and the dotted path of its trainer in `worker.algorithms`. The API reads this
module without importing torch; the worker imports the trainer lazily. The search space that
cognitive control and Optuna explore is derived from the same fields, so the limits live once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Hyperparameters(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


def _p(default: Any, low: float | None = None, high: float | None = None, log: bool = False, doc: str = "") -> Any:
    """A tunable field: bounds become the search space; `log` asks for a log-uniform search."""
    extra: dict[str, Any] = {"log": log}
    return Field(default, ge=low, le=high, description=doc, json_schema_extra=extra)


class DQNCommon(Hyperparameters):
    n_envs: int = _p(8, 1, 64, doc="environments stepped together while collecting")
    lr: float = _p(5e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate")
    gamma: float = _p(0.95, 0.8, 0.999, doc="discount factor")
    batch_size: int = _p(32, 4, 256, log=True, doc="environment steps per minibatch; each carries n agent samples")
    buffer_size: int = _p(20000, 1000, 200000, log=True, doc="replay capacity in environment steps")
    learning_starts: int = _p(1000, 0, 50000, doc="environment steps collected before the first update")
    train_every: int = _p(1, 1, 16, doc="vector steps between updates")
    tau: float = _p(0.01, 0.001, 1.0, log=True, doc="soft target-network update rate (DGN: 0.01)")
    eps_start: float = _p(1.0, 0.0, 1.0, doc="initial exploration rate")
    eps_end: float = _p(0.05, 0.0, 1.0, doc="final exploration rate")
    eps_fraction: float = _p(0.4, 0.01, 1.0, doc="fraction of the budget over which epsilon decays linearly")
    grad_clip: float = _p(10.0, 0.1, 100.0, log=True, doc="gradient norm clip")
    double_q: bool = Field(True, description="double-Q targets (online argmax, target value)")


class CrlCbamParams(DQNCommon):
    """CRL-CBAM: shared Q-network, CNN with CBAM on the grid, DGN-style graph attention."""

    channels: int = _p(32, 4, 64, doc="convolution channels of the grid encoder")
    conv_layers: int = _p(1, 1, 3, doc="full-resolution 3x3 convolutions before CBAM")
    hidden: int = _p(128, 16, 512, log=True, doc="width of the agent embedding")
    reduction: int = _p(8, 1, 32, doc="CBAM channel-attention reduction ratio r (Woo et al.: 16)")
    spatial_kernel: Literal[3, 5, 7] = Field(7, description="CBAM spatial-attention kernel (Woo et al.: 7)")
    use_cbam: bool = Field(True, description="insert CBAM after the convolutions (ablation: off)")
    cbam_batchnorm: bool = Field(
        False, description="batch norm in the spatial gate as in the official CBAM code; off by default (docs/decisions.md)"
    )
    use_comm: bool = Field(True, description="graph attention over neighbours within the communication radius (ablation: off)")
    relation_layers: int = _p(2, 1, 3, doc="graph-attention rounds (DGN: 2)")
    heads: int = _p(4, 1, 8, doc="attention heads per round (DGN: 8)")
    head_dim: int = _p(16, 4, 64, log=True, doc="width of one head (DGN: 16)")


@dataclass(frozen=True)
class AlgorithmEntry:
    name: str
    title: str
    description: str
    params: type[Hyperparameters]
    trainer: str  # "module:function" in worker.algorithms
    version: int = 1
    # Critics tied to the team size cannot be evaluated on another n (robustness experiment).
    transfers_across_n: bool = True

    def defaults(self) -> dict[str, Any]:
        return self.params().model_dump()

    def space(self) -> list[dict[str, Any]]:
        return search_space(self.params)


def search_space(params: type[Hyperparameters]) -> list[dict[str, Any]]:
    """Each field as {name, type, default, low, high, log, choices, description}."""
    out = []
    for name, f in params.model_fields.items():
        ann = f.annotation
        item: dict[str, Any] = {"name": name, "default": f.default, "description": f.description or ""}
        choices = getattr(ann, "__args__", None) if getattr(ann, "__origin__", None) is Literal else None
        if ann is bool:
            item.update(type="bool", choices=[False, True])
        elif choices is not None:
            item.update(type="categorical", choices=list(choices))
        else:
            low = high = None
            for m in f.metadata:
                low = getattr(m, "ge", low)
                high = getattr(m, "le", high)
            extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
            item.update(type="int" if ann is int else "float", low=low, high=high, log=bool(extra.get("log")))
        out.append(item)
    return out


ALGORITHMS: dict[str, AlgorithmEntry] = {}


def register(entry: AlgorithmEntry) -> AlgorithmEntry:
    ALGORITHMS[entry.name] = entry
    return entry


register(
    AlgorithmEntry(
        name="crl_cbam",
        title="CRL-CBAM",
        description=(
            "The paper's method: one Q-network shared by all agents; a small CNN with CBAM (channel "
            "then spatial attention) on each agent's egocentric grid; graph attention over the "
            "neighbours within the communication radius; DQN with replay, a target network and "
            "double-Q targets."
        ),
        params=CrlCbamParams,
        trainer="worker.algorithms.crl_cbam:train",
    )
)


def get(name: str) -> AlgorithmEntry:
    if name not in ALGORITHMS:
        raise KeyError(name)
    return ALGORITHMS[name]


def parse(name: str, hyperparameters: dict[str, Any] | None) -> Hyperparameters:
    """Validate a user's (possibly partial) hyperparameters; pydantic names the field at fault."""
    return get(name).params(**(hyperparameters or {}))


def is_finite_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
