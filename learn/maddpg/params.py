"""MADDPG's hyperparameters (torch-free: the API and cognition read them)."""

from __future__ import annotations

from learn.params import EncoderCommon, EpsilonCommon, tunable


class MaddpgParams(EpsilonCommon, EncoderCommon):
    """MADDPG (Lowe et al. 2017) for discrete actions: per-agent actors on the local observation,
    per-agent centralised critics on the global state and every agent's action, Gumbel-softmax."""

    # The critics' rate keeps the name `lr` every replay learner's rate has (stored libraries and
    # users' scripts name it); its description says what it sets, as actor_lr's does.
    lr: float = tunable(
        5e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate of the critics (actor_lr: the actors')"
    )
    eps_start: float = tunable(
        0.5,
        0.0,
        1.0,
        doc="initial rate of uniform random actions on top of the actors' own sampling",
    )
    actor_lr: float = tunable(
        5e-4, 1e-5, 1e-2, log=True, doc="Adam learning rate of the actors (lr: the critics')"
    )
    gumbel_temperature: float = tunable(
        1.0, 0.1, 5.0, doc="temperature of the Gumbel-softmax relaxation in the actor update"
    )
    logit_reg: float = tunable(
        1e-3, 0.0, 0.1, doc="penalty on squared actor logits (MADDPG's reference code: 1e-3)"
    )
