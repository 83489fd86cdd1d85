"""TRANSFER's hyperparameters (torch-free: the API and cognition read them)."""

from __future__ import annotations

from learn.params import EncoderCommon, LearnerCommon, tunable


class TransferParams(LearnerCommon, EncoderCommon):
    """TRANSFER (Agarwal, Kumar, Sycara 2019): one shared policy with attention message passing
    masked beyond the communication radius, trained with PPO and GAE."""

    n_envs: int = tunable(8, 1, 64, doc="environments stepped together while collecting")
    lr: float = tunable(3e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate (TRANSFER: 1e-4)")
    gamma: float = tunable(0.95, 0.8, 0.999, doc="discount factor (TRANSFER: 0.99)")
    gae_lambda: float = tunable(0.95, 0.5, 1.0, doc="GAE lambda (TRANSFER: 0.95)")
    rollout_steps: int = tunable(
        32, 4, 512, log=True, doc="vector steps per rollout (TRANSFER: 128 with 32 envs)"
    )
    epochs: int = tunable(4, 1, 16, doc="PPO epochs over each rollout (TRANSFER: 4)")
    batch_size: int = tunable(
        64,
        4,
        1024,
        log=True,
        doc="environment steps per PPO minibatch; each carries n agent samples",
    )
    clip: float = tunable(0.2, 0.05, 0.5, doc="PPO ratio clip (TRANSFER: 0.2)")
    entropy_coef: float = tunable(0.01, 0.0, 0.1, doc="entropy bonus (TRANSFER: 0.01)")
    value_coef: float = tunable(0.5, 0.1, 2.0, doc="weight of the value loss")
    grad_clip: float = tunable(0.5, 0.1, 100.0, log=True, doc="gradient norm clip")
    rounds: int = tunable(3, 1, 4, doc="rounds of attention message passing (TRANSFER: 3)")
    heads: int = tunable(4, 1, 8, doc="attention heads per round")
    head_dim: int = tunable(16, 4, 64, log=True, doc="width of one head")
