"""CRL-CBAM, the paper's method: `params` (its hyperparameters, torch-free), `trainer` and
`export` (torch), and ALGORITHM, what the registry knows of it."""

from learn.algorithm import Algorithm, Capabilities
from learn.crl_cbam.params import CrlCbamParams

ALGORITHM = Algorithm(
    name="crl_cbam",
    title="CRL-CBAM",
    description=(
        "The paper's method: one Q-network shared by all agents; a small CNN with CBAM (channel "
        "then spatial attention) on each agent's egocentric grid; graph attention over the "
        "neighbours within the communication radius; DQN with replay, a target network and "
        "double-Q targets."
    ),
    params=CrlCbamParams,
    capabilities=Capabilities(team_size_free=True, warm_start=True),
    trainer_module="learn.crl_cbam.trainer",
    exporter_module="learn.crl_cbam.export",
    loop_speed=1020.0,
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
