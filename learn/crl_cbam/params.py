"""CRL-CBAM's hyperparameters (torch-free: the API and cognition read them)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from learn.params import DQNCommon, EncoderCommon, tunable


class CrlCbamParams(DQNCommon, EncoderCommon):
    """CRL-CBAM: shared Q-network, CNN with CBAM on the grid, DGN-style graph attention."""

    # The encoder's 32 channels and 128-wide embedding (EncoderCommon): 16 and 64 cost a third per
    # update and solved formation-5, but not containment-8 (docs/decisions.md, "The encoder keeps its size").
    # CBAM may sit straight on the observation, so conv_layers may be 0 here.
    conv_layers: int = tunable(
        1,
        0,
        3,
        doc="full-resolution 3x3 convolutions before CBAM (0: CBAM on the observation's channels)",
    )
    reduction: int = tunable(
        8, 1, 32, doc="CBAM channel-attention reduction ratio r (Woo et al.: 16)"
    )
    spatial_kernel: Literal[3, 5, 7] = Field(
        7, description="CBAM spatial-attention kernel (Woo et al.: 7)"
    )
    use_cbam: bool = Field(True, description="insert CBAM after the convolutions (ablation: off)")
    cbam_batchnorm: bool = Field(
        False,
        description="batch norm in the spatial gate as in the official CBAM code; off by default (docs/decisions.md)",
    )
    use_comm: bool = Field(
        True,
        description="graph attention over neighbours within the communication radius (ablation: off)",
    )
    relation_layers: int = tunable(2, 1, 3, doc="graph-attention rounds (DGN: 2)")
    heads: int = tunable(4, 1, 8, doc="attention heads per round (DGN: 8)")
    head_dim: int = tunable(16, 4, 64, log=True, doc="width of one head (DGN: 16)")
    # Fine-tuning (a warm start): a run that starts from a policy explores and steps
    # less. At the scratch settings (eps 1.0, lr 5e-4) formation-7 from a formation-5 policy fell
    # from 13 % to 0 % in the first 2,000 env steps and took longer than from scratch
    # (docs/decisions.md, "Fine-tuning explores and steps less").
    warm_eps_start: float = tunable(
        0.1,
        0.0,
        1.0,
        doc="initial exploration rate of a run that starts from a policy (instead of eps_start)",
    )
    warm_lr: float = tunable(
        2e-4,
        1e-5,
        1e-2,
        log=True,
        doc="Adam learning rate of a run that starts from a policy (instead of lr): Adam's first "
        "steps move every weight by about the rate, which at the scratch rate undoes a trained policy",
    )
    dueling: bool = Field(
        False,
        description="dueling Q head: a state value plus mean-centred action advantages "
        "(Wang et al. 2016)",
    )
    # Advantage learning and a slower target (tau below) widen the gaps between actions' values
    # and steady the policy network: at observation 2 they keep formation-5 and containment-8 at 98
    # to 100 % and carry containment-10 zero-shot from 28 to 85-93 % (docs/decisions.md,
    # "Advantage learning becomes the default").
    action_gap: float = tunable(
        0.9,
        0.0,
        0.99,
        doc="advantage learning's alpha (Bellemare et al. 2016): the target subtracts alpha "
        "times the taken action's gap to the greedy one, widening the gaps between actions' values "
        "(0: the plain Bellman target)",
    )
    tau: float = tunable(
        0.005,
        0.001,
        1.0,
        log=True,
        doc="soft target-network update rate (DGN: 0.01; half of it steadies the target policy)",
    )
    # A formation-5 policy meets ten agents' crowded ring only at evaluation; one trained beside a
    # team of 8 solves formation-10 zero-shot (docs/decisions.md, "Training beside a larger team").
    # Bounded for the API's 4xx, but not searched: it is the user's choice of what to generalise to.
    extra_team: int = Field(
        0,
        ge=0,
        le=200,
        description="agents in one more team trained beside the scenario's own (0: none), on the "
        "same map in its own environments and replay buffer, one update from each per vector step; "
        "the budget counts both teams' env steps, and curve points play the scenario's own team",
        json_schema_extra={"tune": False},
    )
    # The target network's greedy policy beat the online one's in the same runs: 84 against 66 % on
    # containment-8 over three seeds, validation episodes (docs/decisions.md, "The policy's weights").
    policy_weights: Literal["online", "target"] = Field(
        "target",
        description="which network the curve points and the trained policy use: the soft-updated "
        "target network, an average of the online weights over about 1/tau updates, or the online one "
        "(collection always acts with the online one)",
    )
