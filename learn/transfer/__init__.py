"""TRANSFER (Agarwal, Kumar, Sycara 2019): `params` (its hyperparameters, torch-free), `trainer`
and `export` (torch), and ALGORITHM, what the registry knows of it."""

from learn.algorithm import Algorithm, Capabilities
from learn.transfer.params import TransferParams

ALGORITHM = Algorithm(
    name="transfer",
    title="TRANSFER",
    description=(
        "One policy shared by all agents: a grid encoder, rounds of multi-head attention message "
        "passing masked beyond the communication radius, policy and value heads; PPO with GAE."
    ),
    params=TransferParams,
    capabilities=Capabilities(team_size_free=True, on_policy=True, warm_start=True),
    trainer_module="learn.transfer.trainer",
    exporter_module="learn.transfer.export",
    loop_speed=2197.0,
    architecture=("channels", "conv_layers", "hidden", "rounds", "heads", "head_dim"),
)
