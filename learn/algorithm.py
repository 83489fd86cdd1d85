"""What an algorithm is to the service: one object per algorithm, registered by its package.

`learn/<name>/__init__.py` builds its `Algorithm`: the pydantic model of its hyperparameters
(torch-free, so the API reads it), what it can do (`Capabilities`), which of its hyperparameters
shape the network, and the modules that train and export it. Those two import torch, so the object
names them and `trainer()`/`exporter()` load them on first use: the API, which never trains,
never loads torch. `learn.registry` collects the objects; nothing outside an algorithm's package
branches on its name.
"""

from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Literal

from learn.params import Hyperparameters


@dataclass(frozen=True)
class Capabilities:
    # The networks do not depend on the team size: a policy runs (and is evaluated) on any n.
    team_size_free: bool
    # The policy carries a state from step to step (a GRU): acting needs it passed back.
    recurrent: bool = False
    # Learns from its own fresh rollouts (PPO) rather than from a replay buffer.
    on_policy: bool = False
    # A run may start from another run's policy of the same network (warm start).
    warm_start: bool = False


@dataclass(frozen=True)
class Algorithm:
    name: str
    title: str
    description: str
    params: type[Hyperparameters]
    capabilities: Capabilities
    # Modules by name: `trainer` has train(spec, hp, budget, seed, progress, checkpoint, ...),
    # load_policy(saved) and checkpoint_bound(spec, hp); `exporter` has graph(policy).
    trainer_module: str
    exporter_module: str
    # Agent-steps per second of the whole training loop (updates and learning-curve points
    # included) on one worker with one torch thread: bench-loop's `after-1t` column, the slower
    # of N = 8 and 15 (docs/benchmarks.md, 2 cores, 2026-12-16). How a budget becomes wall time;
    # COGRL_WORKER_SPEED scales it to a deployment's workers.
    loop_speed: float
    # The hyperparameters that shape the network: a policy warm-starts another run only if these
    # agree; everything else may differ (tests/test_learning_algorithms.py checks).
    architecture: tuple[str, ...] = ()
    version: int = 1

    def defaults(self) -> dict[str, Any]:
        return dict(_defaults(self.params))

    def space(self) -> list[dict[str, Any]]:
        return search_space(self.params)

    def trainer(self) -> ModuleType:
        return importlib.import_module(self.trainer_module)

    def exporter(self) -> ModuleType:
        return importlib.import_module(self.exporter_module)


@functools.lru_cache
def _defaults(params: type[Hyperparameters]) -> dict[str, Any]:
    # Every selection asks for each algorithm's (the default portfolio); the values are scalars,
    # so the caller's copy of the dict is a copy of them.
    return params().model_dump()


def search_space(params: type[Hyperparameters]) -> list[dict[str, Any]]:
    """Each field as {name, type, default, low, high, log, choices, description}."""
    out = []
    for name, f in params.model_fields.items():
        ann = f.annotation
        item: dict[str, Any] = {
            "name": name,
            "default": f.default,
            "description": f.description or "",
        }
        choices = (
            getattr(ann, "__args__", None) if getattr(ann, "__origin__", None) is Literal else None
        )
        if ann is bool:
            item.update(type="bool", choices=[False, True])
        elif choices is not None:
            item.update(type="categorical", choices=list(choices))
        else:
            low = high = None
            for m in f.metadata:
                low = getattr(m, "ge", low)
                high = getattr(m, "le", high)
            extra = f.json_schema_extra if isinstance(f.json_schema_extra, dict) else {}
            item.update(
                type="int" if ann is int else "float",
                low=low,
                high=high,
                log=bool(extra.get("log")),
                # Bounded so that bad input gets its 4xx, yet left out of what TPE searches.
                tunable=extra.get("tune", True),
            )
        out.append(item)
    return out
