"""The learning network: one training interface over every algorithm of the registry."""

from __future__ import annotations

from types import ModuleType
from typing import Any

import torch

from learn import registry
from learn.common import (
    Checkpoint,
    ProgressFn,
    StopRule,
    TrainOutcome,
    observation_mismatch,
    resolve_device,
)
from learn.files import read_policy
from sim.evaluation import EvaluationResult, Policy, Recording
from sim.evaluation import evaluate as run_protocol
from sim.spec import ScenarioSpec


def _module(algorithm: str) -> ModuleType:
    """The algorithm's trainer: `train(spec, hp, budget, seed, progress, checkpoint, device=)`,
    `load_policy(saved)` and `checkpoint_bound(spec, hp)` (a KeyError names an unknown one)."""
    return registry.get(algorithm).trainer()


def train(
    spec: ScenarioSpec,
    algorithm: str,
    hyperparameters: dict[str, Any] | None,
    budget: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint: Checkpoint | None = None,
    warm_start: bytes | None = None,
    stop: StopRule | None = None,
    device: str | torch.device = "cpu",
) -> TrainOutcome:
    """Train `algorithm` on `spec` with schedules over `budget` environment steps; resumes from
    `checkpoint`. `stop` may end the run earlier (its target met, a plateau) or let it run on to
    its cap (learn.common.StopRule); without one the run takes exactly `budget` env steps.

    `device` ("cpu", "cuda", "cuda:N"): where the networks, the replayed batches and the updates
    live; the simulator stays NumPy on the CPU, and the policy file and checkpoints hold CPU
    tensors. One that cannot train here is refused first (learn.common.InvalidDevice). On the
    CPU a seed gives the same weights as it always did; the initial weights are drawn on the CPU
    on every device, so a GPU run starts where the CPU run does.

    `warm_start`, a policy file of the same algorithm and architecture, starts the network from its
    weights instead of at random: fine-tuning a neighbouring case's policy (any team size and map,
    for the algorithms whose networks do not depend on n). A checkpoint, when there is one, wins.
    With a target, a starting policy that already meets it is kept without training (recall).
    """
    where = resolve_device(device)
    hp = registry.parse_for_run(algorithm, hyperparameters)
    if warm_start is None:
        return _module(algorithm).train(
            spec, hp, budget, seed, progress, checkpoint, stop=stop, device=where
        )
    if not registry.get(algorithm).capabilities.warm_start:
        raise registry.InvalidRun(
            f"{algorithm}'s networks are sized for one team; it cannot start from a policy"
        )
    try:
        saved = _read_policy(warm_start)
    except ValueError as exc:  # a refused or foreign file: it will not fit on a retry either
        raise registry.InvalidRun(f"the warm-start policy cannot be used: {exc}") from exc
    return _module(algorithm).train(
        spec, hp, budget, seed, progress, checkpoint, warm_start=saved, stop=stop, device=where
    )


def checkpoint_bound(
    spec: ScenarioSpec, algorithm: str, hyperparameters: dict[str, Any] | None
) -> int:
    """The most bytes a checkpoint of this run can take, full replay buffers included (under
    learn.common.CHECKPOINT_LIMIT at every scenario size: tests/test_files.py)."""
    hp = registry.parse(algorithm, hyperparameters)
    return int(_module(algorithm).checkpoint_bound(spec, hp))


def _read_policy(blob: bytes) -> dict[str, Any]:
    saved = read_policy(blob)  # FileRefused (a ValueError) names a pickle or a foreign file
    reason = observation_mismatch(saved)
    if reason is not None:
        raise ValueError(reason)
    return saved


def load_policy(blob: bytes) -> Policy:
    saved = _read_policy(blob)
    return _module(saved["algorithm"]).load_policy(saved)


def evaluate(
    policy: Policy,
    spec: ScenarioSpec,
    episodes: int,
    seeds: list[int] | None = None,
    record: int = 0,
) -> tuple[EvaluationResult, list[Recording]]:
    """The protocol of docs/scenarios.md, "Evaluation protocol" (sim.evaluation), the same for every algorithm."""
    return run_protocol(policy, spec, episodes, seeds, record)
