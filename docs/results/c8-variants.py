"""Experiment driver (2026-12-17 night; not part of the package): containment-8 at the
registry defaults but for one change, trained through `learn.training.train` as the bench trains,
the kept policy played on validation seeds 1e9 + 0 to 139 and judged on 1e9 + 40 to 139, the same
judge as keep-best-replay.json, whose defaults runs used the same training seeds (100, 10).
The change is a hyperparameter (JSON) or a success bonus: BONUS added to every agent's learning
reward on the step its team succeeds (the replay buffer's `add`, wrapped here; not a registry
option). Records in validation-issue11.jsonl (`bonus1_c8_*`, `epsfrac02_c8_*`, `b64te2_c8_*`).

    PYTHONPATH=. .venv/bin/python docs/results/c8-variants.py containment-8 100 120000 1.0 OUT
    PYTHONPATH=. .venv/bin/python docs/results/c8-variants.py containment-8 100 120000 0 OUT '{"eps_fraction": 0.2}'
"""

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from learn.crl_cbam.trainer import load_policy
from learn.files import read_policy
from learn.replay import Replay
from learn.training import evaluate, train
from sim import preset
from sim.evaluation import validation_seeds


def with_bonus(bonus: float) -> None:
    """Every stored transition's reward gains `bonus` on its team's success step: one wrap of
    `Replay.add`, where `explore_step` stores the credited reward."""
    add = Replay.add

    def add_with_bonus(self, state, actions, reward, terminated, next_state):  # type: ignore[no-untyped-def]
        reward = (reward + bonus * terminated[:, None]).astype(np.float32)
        return add(self, state, actions, reward, terminated, next_state)

    Replay.add = add_with_bonus  # type: ignore[method-assign]


JUDGE = slice(40, 140)  # validation seeds 1e9 + 40 to 139; 0 to 39 stay the curve's and the rules'


def judge(policy: Any, name: str = "containment-8") -> dict[str, Any]:
    """Play `policy` on validation seeds 1e9 + 0 to 139 and judge it on 1e9 + 40 to 139, as
    keep-best-replay.json does; c8-curriculum.py, c8-ensemble.py and c8-outside.py judge with
    this too."""
    result, _ = evaluate(policy, preset(name), 140, validation_seeds(140))
    success = np.array(result.success, bool)
    return {
        "judge_40_139": 100 * float(success[JUDGE].mean()),
        "v0_29": 100 * float(success[:30].mean()),
        "steps_judge": float(np.mean(np.array(result.steps)[JUDGE])),
        "success": [bool(x) for x in success],
    }


def train_and_judge(
    name: str, seed: int, budget: int, hp: dict[str, Any] | None, out: Path, **extra: Any
) -> dict[str, Any]:
    """Train crl_cbam as the bench does, judge the kept policy and write OUT/policy.safetensors and
    OUT/result.json; `extra` (what the driver changed) goes into the record after the budget,
    read when the record is written, so a dict filled during training is recorded filled."""
    t0 = time.time()
    outcome = train(preset(name), "crl_cbam", hp, budget, seed)
    wall = time.time() - t0
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.safetensors").write_bytes(outcome.policy_blob)
    judged = judge(load_policy(read_policy(outcome.policy_blob)), name)
    del judged["success"]
    record = {
        "preset": name,
        "seed": seed,
        "budget": budget,
        **extra,
        "hp": hp,
        "wall_s": wall,
        "kept_at": outcome.kept_at,
        **judged,
        "curve": outcome.curve,
    }
    (out / "result.json").write_text(json.dumps(record, default=str))
    print(json.dumps(record, default=str))
    return record


if __name__ == "__main__":
    name, seed, budget, bonus = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    hp = json.loads(sys.argv[6]) if len(sys.argv) > 6 else None
    torch.set_num_threads(1)
    if bonus:
        with_bonus(bonus)
    train_and_judge(name, seed, budget, hp, Path(sys.argv[5]), bonus=bonus)
