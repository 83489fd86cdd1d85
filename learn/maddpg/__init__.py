"""MADDPG: `params` (its hyperparameters, torch-free), `trainer` and `export` (torch), and
ALGORITHM, what the registry knows of it."""

from learn.algorithm import Algorithm, Capabilities
from learn.maddpg.params import MaddpgParams

ALGORITHM = Algorithm(
    name="maddpg",
    title="MADDPG",
    description=(
        "Decentralised actors (a shared grid encoder, one output head per agent) and centralised "
        "critics over the global state and every agent's action; Gumbel-softmax for the discrete "
        "actions. The critics and the per-agent heads are sized for the training team."
    ),
    params=MaddpgParams,
    # The critics and the per-agent heads are sized for the training team.
    capabilities=Capabilities(team_size_free=False),
    trainer_module="learn.maddpg.trainer",
    exporter_module="learn.maddpg.export",
    loop_speed=1860.0,
)
