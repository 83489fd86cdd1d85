"""What every algorithm's hyperparameters share: the pydantic base, tunable fields with bounds, and
the groups of fields the learners have in common. Torch-free, so the API reads it without torch."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field


class Hyperparameters(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


def tunable(
    default: Any,
    low: float | None = None,
    high: float | None = None,
    log: bool = False,
    doc: str = "",
) -> Any:
    """A tunable field: bounds become the search space; `log` asks for a log-uniform search."""
    extra: dict[str, Any] = {"log": log}
    return Field(default, ge=low, le=high, description=doc, json_schema_extra=extra)


class LearnerCommon(Hyperparameters):
    """What every learner shares: which reward each agent learns from (docs/scenarios.md, "Reward and credit"), and which
    weights the trained policy keeps."""

    credit: Literal["own", "team"] = Field(
        "own",
        description="reward each agent learns from: its own matched distance and collision (own), or the "
        "team mean given to every agent (team, TRANSFER's original signal)",
    )
    keep_best: bool = Field(
        True,
        description="the policy keeps the weights of its best learning-curve point on validation seeds, "
        "not the last (off: the last)",
    )


class ReplayCommon(LearnerCommon):
    """What every off-policy learner with a replay buffer and target networks shares."""

    n_envs: int = tunable(8, 1, 64, doc="environments stepped together while collecting")
    lr: float = tunable(5e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate")
    lr_final: float = tunable(
        1.0,
        0.01,
        1.0,
        doc="learning rate at the end of the budget, as a fraction of the first: "
        "linear decay (1: constant)",
    )
    gamma: float = tunable(0.95, 0.8, 0.999, doc="discount factor")
    batch_size: int = tunable(
        32, 4, 256, log=True, doc="environment steps per minibatch; each carries n agent samples"
    )
    buffer_size: int = tunable(
        20000, 1000, 200000, log=True, doc="replay capacity in environment steps"
    )
    learning_starts: int = tunable(
        1000, 0, 50000, doc="environment steps collected before the first update"
    )
    train_every: int = tunable(1, 1, 16, doc="vector steps between updates")
    tau: float = tunable(
        0.01, 0.001, 1.0, log=True, doc="soft target-network update rate (DGN: 0.01)"
    )


class EpsilonCommon(ReplayCommon):
    eps_start: float = tunable(1.0, 0.0, 1.0, doc="initial exploration rate")
    eps_end: float = tunable(0.05, 0.0, 1.0, doc="final exploration rate")
    eps_fraction: float = tunable(
        0.4, 0.01, 1.0, doc="fraction of the budget over which epsilon decays linearly"
    )
    grad_clip: float = tunable(10.0, 0.1, 100.0, log=True, doc="gradient norm clip")


class DQNCommon(EpsilonCommon):
    double_q: bool = Field(True, description="double-Q targets (online argmax, target value)")
    n_step: int = tunable(
        1, 1, 10, doc="steps of reward summed before bootstrapping (n-step returns)"
    )
    prioritised: float = tunable(
        0.0,
        0.0,
        1.0,
        doc="prioritised replay exponent alpha on |TD error| (0: uniform; "
        "Schaul et al.: 0.6); importance weights anneal from 0.4 to 1; one-step targets only "
        "(with n_step > 1 replay stays uniform)",
    )


class EncoderCommon(Hyperparameters):
    """The grid encoder every baseline shares with CRL-CBAM (without CBAM)."""

    channels: int = tunable(32, 4, 64, doc="convolution channels of the grid encoder")
    conv_layers: int = tunable(1, 1, 3, doc="full-resolution 3x3 convolutions of the grid encoder")
    hidden: int = tunable(128, 16, 512, log=True, doc="width of the agent embedding")
