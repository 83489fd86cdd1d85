"""R-MADDPG (Wang, Everett, How 2019): MADDPG with recurrent actors and critic.

A GRU (not an LSTM: one state tensor to carry and checkpoint, fewer parameters, and the same
choice the reference code offers) follows the grid encoder of every actor and the input layers of
the centralised critic. It is trained on replayed runs of `seq_len` consecutive steps of one
environment from a zero state (states reset where a replayed episode starts); acting carries the
actors' state from step to step and zeroes it when an environment starts a new episode. The
update itself is MADDPG's (learn.maddpg.trainer), written over sequences.
"""

from __future__ import annotations

from typing import Any

import torch

from learn.common import Checkpoint, ProgressFn, StopRule, TrainOutcome
from learn.maddpg import trainer as maddpg
from learn.r_maddpg.params import RMaddpgParams
from sim.spec import ScenarioSpec

NAME = "r_maddpg"


def load_policy(saved: dict[str, Any]) -> maddpg.ActorPolicy:
    return maddpg.load_policy(saved, RMaddpgParams, recurrent=True)


def checkpoint_bound(spec: ScenarioSpec, hp: RMaddpgParams) -> int:
    return maddpg.checkpoint_bound(spec, hp, recurrent=True, seq_len=hp.seq_len)


def train(
    spec: ScenarioSpec,
    hp: RMaddpgParams,
    budget: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint: Checkpoint | None = None,
    stop: StopRule | None = None,
    device: torch.device | None = None,
) -> TrainOutcome:
    return maddpg.train(
        spec,
        hp,
        budget,
        seed,
        progress,
        checkpoint,
        name=NAME,
        recurrent=True,
        seq_len=hp.seq_len,
        stop=stop,
        device=device,
    )
