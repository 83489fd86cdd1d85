"""R-MADDPG: `params` (its hyperparameters, torch-free), `trainer` and `export` (torch), and
ALGORITHM, what the registry knows of it."""

from learn.algorithm import Algorithm, Capabilities
from learn.r_maddpg.params import RMaddpgParams

ALGORITHM = Algorithm(
    name="r_maddpg",
    title="R-MADDPG",
    description="MADDPG with a GRU in every actor and in the critic, trained on replayed sequences.",
    params=RMaddpgParams,
    capabilities=Capabilities(team_size_free=False, recurrent=True),
    trainer_module="learn.r_maddpg.trainer",
    exporter_module="learn.r_maddpg.export",
    loop_speed=1336.0,
)
