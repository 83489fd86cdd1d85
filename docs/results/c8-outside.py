"""Experiment driver (issue 11, 2026-12-18; not part of the package): containment-8 at the
registry defaults, but every agent's learning reward loses PENALTY on each step it ends outside
the success threshold of its matched slot. SCENARIOS.md's reward is unchanged: only what the
learner stores (explore_step's credited reward, wrapped here). Judged as c8-variants.py judges.

    PYTHONPATH=. .venv/bin/python docs/results/c8-outside.py containment-8 100 120000 0.5 OUT
"""

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import learn.crl_cbam.trainer as trainer
from learn.common import credited, loads
from learn.training import train
from sim import preset

_spec = importlib.util.spec_from_file_location(
    "c8_variants", Path(__file__).with_name("c8-variants.py")
)
assert _spec and _spec.loader
c8_variants = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(c8_variants)


def with_outside_penalty(penalty: float) -> None:
    def explore_step(world, replay, explore, chosen, eps, credit):  # type: ignore[no-untyped-def]
        random = explore.integers(0, 5, size=chosen.shape)
        actions = np.where(explore.random(chosen.shape) < eps, random, chosen)
        before = world.state
        out = world.step(actions)
        outside = out.distance >= world.spec.success_threshold
        reward = (credited(out.reward, credit) - penalty * outside).astype(np.float32)
        replay.add(before, actions, reward, out.terminated, out.final_state)
        return out.obs

    trainer.explore_step = explore_step  # type: ignore[assignment]


if __name__ == "__main__":
    name, seed, budget, penalty = (
        sys.argv[1],
        int(sys.argv[2]),
        int(sys.argv[3]),
        float(sys.argv[4]),
    )
    out = Path(sys.argv[5])
    hp = json.loads(sys.argv[6]) if len(sys.argv) > 6 else None
    torch.set_num_threads(1)
    with_outside_penalty(penalty)
    t0 = time.time()
    outcome = train(preset(name), "crl_cbam", hp, budget, seed)
    wall = time.time() - t0
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.pt").write_bytes(outcome.policy_blob)
    judged = c8_variants.judge(trainer.load_policy(loads(outcome.policy_blob)), name)
    del judged["success"]
    record = {
        "preset": name,
        "seed": seed,
        "budget": budget,
        "outside_penalty": penalty,
        "hp": hp,
        "wall_s": wall,
        "kept_at": outcome.kept_at,
        **judged,
        "curve": outcome.curve,
    }
    (out / "result.json").write_text(json.dumps(record, default=str))
    print(json.dumps(record, default=str))
