"""Experiment driver (2026-12-18; not part of the package): containment-8 at the
registry defaults, but every agent's learning reward loses PENALTY on each step it ends outside
the success threshold of its matched slot. docs/scenarios.md's reward is unchanged: only what the
learner stores (the training worlds' step, wrapped here). Judged as c8-variants.py judges.

    PYTHONPATH=. .venv/bin/python docs/results/c8-outside.py containment-8 100 120000 0.5 OUT
"""

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import torch

from sim.world import Step, World

_spec = importlib.util.spec_from_file_location(
    "c8_variants", Path(__file__).with_name("c8-variants.py")
)
assert _spec and _spec.loader
c8_variants = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(c8_variants)


def with_outside_penalty(penalty: float) -> None:
    """Training worlds (auto-reset on) return the penalised reward to the trainer's own
    `explore_step`; evaluation worlds (auto-reset off) keep docs/scenarios.md's."""
    step = World.step

    def penalised(self: World, actions: np.ndarray) -> Step:
        out = step(self, actions)
        if not self.auto_reset:
            return out
        outside = out.distance >= self.spec.success_threshold
        return dataclasses.replace(out, reward=(out.reward - penalty * outside).astype(np.float32))

    World.step = penalised  # type: ignore[method-assign]


if __name__ == "__main__":
    name, seed, budget, penalty = (
        sys.argv[1],
        int(sys.argv[2]),
        int(sys.argv[3]),
        float(sys.argv[4]),
    )
    hp = json.loads(sys.argv[6]) if len(sys.argv) > 6 else None
    torch.set_num_threads(1)
    with_outside_penalty(penalty)
    c8_variants.train_and_judge(name, seed, budget, hp, Path(sys.argv[5]), outside_penalty=penalty)
