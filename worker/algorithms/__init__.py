"""The learning network: one training interface over every algorithm of the registry."""

from __future__ import annotations

import importlib
from typing import Any

from app import registry
from sim.evaluation import EvaluationResult, Policy, Recording, evaluate as run_protocol
from sim.spec import ScenarioSpec
from worker.algorithms.common import POLICY_FORMAT, Checkpoint, ProgressFn, TrainOutcome, loads


def _module(algorithm: str) -> Any:
    path = registry.get(algorithm).trainer.split(":")[0]
    return importlib.import_module(path)


def train(
    spec: ScenarioSpec,
    algorithm: str,
    hyperparameters: dict[str, Any] | None,
    budget: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint: Checkpoint | None = None,
) -> TrainOutcome:
    """Train `algorithm` on `spec` for `budget` environment steps; resumes from `checkpoint`."""
    hp = registry.parse(algorithm, hyperparameters)
    return _module(algorithm).train(spec, hp, budget, seed, progress, checkpoint)


def load_policy(blob: bytes) -> Policy:
    saved = loads(blob)
    if saved.get("format") != POLICY_FORMAT:
        raise ValueError("not a cogrl policy file")
    return _module(saved["algorithm"]).load_policy(saved)


def evaluate(
    policy: Policy, spec: ScenarioSpec, episodes: int, seeds: list[int] | None = None, record: int = 0
) -> tuple[EvaluationResult, list[Recording]]:
    """The protocol of SCENARIOS.md (sim.evaluation), the same for every algorithm."""
    return run_protocol(policy, spec, episodes, seeds, record)
