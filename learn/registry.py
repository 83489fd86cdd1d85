"""The algorithm and hyperparameter base (A, Lambda) of the paper's memory module.

Each algorithm is a name, a pydantic model of its hyperparameters (type, bounds, default and a
docstring per field, in `learn/<algorithm>/params.py` beside its trainer) and what the service
says about it. This module imports no torch, so the API reads it without torch; `learn.training`
maps each name to its trainer module. The search space that cognitive control and Optuna explore
is derived from the same fields, so the limits live once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from pydantic import ValidationError

from learn.crl_cbam.params import CrlCbamParams
from learn.maddpg.params import MaddpgParams
from learn.params import Hyperparameters
from learn.r_maddpg.params import RMaddpgParams
from learn.transfer.params import TransferParams

__all__ = [
    "ALGORITHMS",
    "AlgorithmEntry",
    "CrlCbamParams",
    "Hyperparameters",
    "MaddpgParams",
    "RMaddpgParams",
    "TransferParams",
    "get",
    "parse",
    "search_space",
]


@dataclass(frozen=True)
class AlgorithmEntry:
    name: str
    title: str
    description: str
    params: type[Hyperparameters]
    version: int = 1
    # Critics tied to the team size cannot be evaluated on another n (robustness experiment).
    transfers_across_n: bool = True
    # The hyperparameters that shape the network: a policy starts another run (policy transfer)
    # only if these agree; everything else may differ (tests/test_learning_algorithms.py checks).
    architecture: tuple[str, ...] = ()

    def defaults(self) -> dict[str, Any]:
        return self.params().model_dump()

    def space(self) -> list[dict[str, Any]]:
        return search_space(self.params)


def search_space(params: type[Hyperparameters]) -> list[dict[str, Any]]:
    """Each field as {name, type, default, low, high, log, choices, description}."""
    out = []
    for name, f in params.model_fields.items():
        ann = f.annotation
        item: dict[str, Any] = {
            "name": name,
            "default": f.default,
            "description": f.description or "",
        }
        choices = (
            getattr(ann, "__args__", None) if getattr(ann, "__origin__", None) is Literal else None
        )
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
            item.update(
                type="int" if ann is int else "float",
                low=low,
                high=high,
                log=bool(extra.get("log")),
                # Bounded so that bad input gets its 4xx, yet left out of what TPE searches.
                tunable=extra.get("tune", True),
            )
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
        architecture=(
            "channels",
            "conv_layers",
            "hidden",
            "reduction",
            "spatial_kernel",
            "use_cbam",
            "cbam_batchnorm",
            "use_comm",
            "relation_layers",
            "heads",
            "head_dim",
            "dueling",
        ),
    )
)

register(
    AlgorithmEntry(
        name="maddpg",
        title="MADDPG",
        description=(
            "Decentralised actors (a shared grid encoder, one output head per agent) and centralised "
            "critics over the global state and every agent's action; Gumbel-softmax for the discrete "
            "actions. The critics and the per-agent heads are sized for the training team."
        ),
        params=MaddpgParams,
        transfers_across_n=False,
    )
)
register(
    AlgorithmEntry(
        name="r_maddpg",
        title="R-MADDPG",
        description="MADDPG with a GRU in every actor and in the critic, trained on replayed sequences.",
        params=RMaddpgParams,
        transfers_across_n=False,
    )
)
register(
    AlgorithmEntry(
        name="transfer",
        title="TRANSFER",
        description=(
            "One policy shared by all agents: a grid encoder, rounds of multi-head attention message "
            "passing masked beyond the communication radius, policy and value heads; PPO with GAE."
        ),
        params=TransferParams,
        architecture=("channels", "conv_layers", "hidden", "rounds", "heads", "head_dim"),
    )
)


def get(name: str) -> AlgorithmEntry:
    if name not in ALGORITHMS:
        raise KeyError(name)
    return ALGORITHMS[name]


class InvalidRun(ValueError):
    """A run that fails the same way however often it is tried: hyperparameters that do not
    parse, a starting policy that does not fit. Workers fail it at once instead of retrying."""


def parse(name: str, hyperparameters: dict[str, Any] | None) -> Hyperparameters:
    """Validate a user's (possibly partial) hyperparameters; pydantic names the field at fault."""
    return get(name).params(**(hyperparameters or {}))


def parse_for_run(name: str, hyperparameters: dict[str, Any] | None) -> Hyperparameters:
    """`parse` for a run about to train: a field at fault is an InvalidRun."""
    try:
        return parse(name, hyperparameters)
    except ValidationError as exc:
        raise InvalidRun(f"the hyperparameters of {name} do not parse: {exc}") from exc
