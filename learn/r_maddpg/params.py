"""R-MADDPG's hyperparameters (torch-free: the API and cognition read them)."""

from __future__ import annotations

from learn.maddpg.params import MaddpgParams
from learn.params import tunable


class RMaddpgParams(MaddpgParams):
    """R-MADDPG (Wang, Everett, How 2019): MADDPG with a GRU in the actor and in the critic."""

    seq_len: int = tunable(
        8,
        2,
        40,
        doc="length of the replayed sequences the GRUs are trained on (BPTT, zero initial state)",
    )
