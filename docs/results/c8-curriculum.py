"""Experiment driver (2026-12-17 night; not part of the package): a start curriculum on
containment-8. A training episode starts, with probability p (0.5, falling linearly to 0 at half
the budget), with every agent within 0.4 m of a distinct slot of its ring; otherwise, and in every
evaluation world (auto_reset off), as the simulator draws it. Registry defaults otherwise,
trained through `learn.training.train`; the kept policy is judged as c8-variants.py judges
(validation seeds 1e9 + 40 to 139). Record `curriculum_c8_s100` in validation-issue11.jsonl.

    PYTHONPATH=. .venv/bin/python docs/results/c8-curriculum.py containment-8 100 120000 OUT
"""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import torch

import sim.world as W
from sim import layout
from sim.assignment import slots
from sim.state import State

name, seed, budget, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4])
torch.set_num_threads(1)
TOTAL = budget / 8
count = {"v": 0, "near": 0, "resets": 0}
crng = np.random.default_rng([seed, 77])
orig_step, orig_reset_rows = W.World.step, W.World._reset_rows


def step(self, actions):
    if self.auto_reset:
        count["v"] += 1
    return orig_step(self, actions)


def reset_rows(self, rows):
    orig_reset_rows(self, rows)
    if not self.auto_reset:
        return
    p = 0.5 * max(0.0, 1 - count["v"] / (0.5 * TOTAL))
    spec = self.spec
    pos = self.state.pos.copy()
    half = spec.map_size / 2 - spec.agent_radius
    solid = (
        np.concatenate([self.state.obstacles, self.state.landmarks], axis=1)
        if spec.embodied_landmarks
        else self.state.obstacles
    )
    changed = False
    for b in rows:
        count["resets"] += 1
        if crng.random() >= p:
            continue
        sl = self._slots[b][crng.permutation(spec.n_agents)]
        for _ in range(50):
            r = 0.4 * np.sqrt(crng.random(spec.n_agents))
            a = crng.uniform(0, 2 * np.pi, spec.n_agents)
            cand = np.clip(sl + np.stack([r * np.cos(a), r * np.sin(a)], -1), -half, half)
            if not layout._overlapping(spec, cand[None], solid[b : b + 1]).any():
                pos[b] = cand
                changed = True
                count["near"] += 1
                break
    if changed:
        st = self.state
        self.state = State(pos, st.landmarks, st.obstacles, st.t, st.last_action)
        self._slots = slots(spec, pos, st.landmarks)


W.World.step, W.World._reset_rows = step, reset_rows
spec_v = importlib.util.spec_from_file_location(
    "c8_variants", Path(__file__).with_name("c8-variants.py")
)
variants = importlib.util.module_from_spec(spec_v)
spec_v.loader.exec_module(variants)
variants.train_and_judge(
    name,
    seed,
    budget,
    None,
    out,
    curriculum="p 0.5 -> 0 at half the budget, within 0.4 m of a distinct slot",
    counts=count,
)
