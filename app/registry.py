"""The algorithm and hyperparameter base (A, Lambda) of the paper's memory module.

Each algorithm is a name, a pydantic model of its hyperparameters (type, bounds, default and a
docstring per field) and the dotted path of its trainer in `worker.algorithms`. The API reads this
module without importing torch; the worker imports the trainer lazily. The search space that
cognitive control and Optuna explore is derived from the same fields, so the limits live once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Hyperparameters(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


def _p(default: Any, low: float | None = None, high: float | None = None, log: bool = False, doc: str = "") -> Any:
    """A tunable field: bounds become the search space; `log` asks for a log-uniform search."""
    extra: dict[str, Any] = {"log": log}
    return Field(default, ge=low, le=high, description=doc, json_schema_extra=extra)


class LearnerCommon(Hyperparameters):
    """What every learner shares: which reward each agent learns from (SCENARIOS.md), and which
    weights the trained policy keeps."""

    credit: Literal["own", "team"] = Field(
        "own",
        description="reward each agent learns from: its own matched distance and collision (own), or the "
        "team mean given to every agent (team, TRANSFER's original signal)",
    )
    keep_best: bool = Field(
        True, description="the policy keeps the weights of its best learning-curve point on validation seeds, "
        "not the last (off: the last)",
    )


class ReplayCommon(LearnerCommon):
    """What every off-policy learner with a replay buffer and target networks shares."""

    n_envs: int = _p(8, 1, 64, doc="environments stepped together while collecting")
    lr: float = _p(5e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate")
    lr_final: float = _p(1.0, 0.01, 1.0, doc="learning rate at the end of the budget, as a fraction of the first: "
                         "linear decay (1: constant)")
    gamma: float = _p(0.95, 0.8, 0.999, doc="discount factor")
    batch_size: int = _p(32, 4, 256, log=True, doc="environment steps per minibatch; each carries n agent samples")
    buffer_size: int = _p(20000, 1000, 200000, log=True, doc="replay capacity in environment steps")
    learning_starts: int = _p(1000, 0, 50000, doc="environment steps collected before the first update")
    train_every: int = _p(1, 1, 16, doc="vector steps between updates")
    tau: float = _p(0.01, 0.001, 1.0, log=True, doc="soft target-network update rate (DGN: 0.01)")


class EpsilonCommon(ReplayCommon):
    eps_start: float = _p(1.0, 0.0, 1.0, doc="initial exploration rate")
    eps_end: float = _p(0.05, 0.0, 1.0, doc="final exploration rate")
    eps_fraction: float = _p(0.4, 0.01, 1.0, doc="fraction of the budget over which epsilon decays linearly")
    grad_clip: float = _p(10.0, 0.1, 100.0, log=True, doc="gradient norm clip")


class DQNCommon(EpsilonCommon):
    double_q: bool = Field(True, description="double-Q targets (online argmax, target value)")
    n_step: int = _p(1, 1, 10, doc="steps of reward summed before bootstrapping (n-step returns)")
    prioritised: float = _p(0.0, 0.0, 1.0, doc="prioritised replay exponent alpha on |TD error| (0: uniform; "
                            "Schaul et al.: 0.6); importance weights anneal from 0.4 to 1; one-step targets only "
                            "(with n_step > 1 replay stays uniform)")


class EncoderCommon(Hyperparameters):
    """The grid encoder every baseline shares with CRL-CBAM (without CBAM)."""

    channels: int = _p(32, 4, 64, doc="convolution channels of the grid encoder")
    conv_layers: int = _p(1, 1, 3, doc="full-resolution 3x3 convolutions of the grid encoder")
    hidden: int = _p(128, 16, 512, log=True, doc="width of the agent embedding")


class CrlCbamParams(DQNCommon):
    """CRL-CBAM: shared Q-network, CNN with CBAM on the grid, DGN-style graph attention."""

    # 32 and 128: 16 and 64 cost a third per update and solved formation-5, but not containment-8
    # (docs/decisions.md, "The encoder keeps its size").
    channels: int = _p(32, 4, 64, doc="convolution channels of the grid encoder")
    conv_layers: int = _p(1, 0, 3, doc="full-resolution 3x3 convolutions before CBAM (0: CBAM on the observation's channels)")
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
    dueling: bool = Field(False, description="dueling Q head: a state value plus mean-centred action advantages "
                          "(Wang et al. 2016)")


class MaddpgParams(EpsilonCommon, EncoderCommon):
    """MADDPG (Lowe et al. 2017) for discrete actions: per-agent actors on the local observation,
    per-agent centralised critics on the global state and every agent's action, Gumbel-softmax."""

    eps_start: float = _p(0.5, 0.0, 1.0, doc="initial rate of uniform random actions on top of the actors' own sampling")
    actor_lr: float = _p(5e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate of the actors (`lr` is the critics')")
    gumbel_temperature: float = _p(1.0, 0.1, 5.0, doc="temperature of the Gumbel-softmax relaxation in the actor update")
    logit_reg: float = _p(1e-3, 0.0, 0.1, doc="penalty on squared actor logits (MADDPG's reference code: 1e-3)")


class RMaddpgParams(MaddpgParams):
    """R-MADDPG (Wang, Everett, How 2019): MADDPG with a GRU in the actor and in the critic."""

    seq_len: int = _p(8, 2, 40, doc="length of the replayed sequences the GRUs are trained on (BPTT, zero initial state)")


class TransferParams(LearnerCommon, EncoderCommon):
    """TRANSFER (Agarwal, Kumar, Sycara 2019): one shared policy with attention message passing
    masked beyond the communication radius, trained with PPO and GAE."""

    n_envs: int = _p(8, 1, 64, doc="environments stepped together while collecting")
    lr: float = _p(3e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate (TRANSFER: 1e-4)")
    gamma: float = _p(0.95, 0.8, 0.999, doc="discount factor (TRANSFER: 0.99)")
    gae_lambda: float = _p(0.95, 0.5, 1.0, doc="GAE lambda (TRANSFER: 0.95)")
    rollout_steps: int = _p(32, 4, 512, log=True, doc="vector steps per rollout (TRANSFER: 128 with 32 envs)")
    epochs: int = _p(4, 1, 16, doc="PPO epochs over each rollout (TRANSFER: 4)")
    batch_size: int = _p(64, 4, 1024, log=True, doc="environment steps per PPO minibatch; each carries n agent samples")
    clip: float = _p(0.2, 0.05, 0.5, doc="PPO ratio clip (TRANSFER: 0.2)")
    entropy_coef: float = _p(0.01, 0.0, 0.1, doc="entropy bonus (TRANSFER: 0.01)")
    value_coef: float = _p(0.5, 0.1, 2.0, doc="weight of the value loss")
    grad_clip: float = _p(0.5, 0.1, 100.0, log=True, doc="gradient norm clip")
    rounds: int = _p(3, 1, 4, doc="rounds of attention message passing (TRANSFER: 3)")
    heads: int = _p(4, 1, 8, doc="attention heads per round")
    head_dim: int = _p(16, 4, 64, log=True, doc="width of one head")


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
        trainer="worker.algorithms.maddpg:train",
        transfers_across_n=False,
    )
)
register(
    AlgorithmEntry(
        name="r_maddpg",
        title="R-MADDPG",
        description="MADDPG with a GRU in every actor and in the critic, trained on replayed sequences.",
        params=RMaddpgParams,
        trainer="worker.algorithms.r_maddpg:train",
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
        trainer="worker.algorithms.transfer:train",
    )
)


def get(name: str) -> AlgorithmEntry:
    if name not in ALGORITHMS:
        raise KeyError(name)
    return ALGORITHMS[name]


def parse(name: str, hyperparameters: dict[str, Any] | None) -> Hyperparameters:
    """Validate a user's (possibly partial) hyperparameters; pydantic names the field at fault."""
    return get(name).params(**(hyperparameters or {}))

