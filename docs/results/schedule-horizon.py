"""Which budget the schedules run over under the stop rule: the expected env steps (the proposal
before its margin) or the cap (the proposal with it). One crl_cbam run at the registry defaults
per (preset, seed, choice), target 95 % on the confirmation episodes; prints the env steps and
wall time to the stop. Validation seeds only (curve points and confirmations).

    .venv/bin/python docs/results/schedule-horizon.py formation-5 0 expected
"""

from __future__ import annotations

import json
import sys
import time

import torch

from app.library.budgets import MARGIN, _round_up, size_fit
from learn.common import StopRule
from learn.training import train
from sim import preset

name, seed, choice = sys.argv[1], int(sys.argv[2]), sys.argv[3]
torch.set_num_threads(1)
spec = preset(name)
expected = _round_up(size_fit(spec.kind, spec.n_agents))
cap = _round_up(expected * MARGIN)
budget = expected if choice == "expected" else cap
t = time.perf_counter()
out = train(spec, "crl_cbam", None, budget, seed, stop=StopRule(success_rate=95.0, cap=cap))
print(
    json.dumps(
        {
            "preset": name,
            "seed": seed,
            "schedules_over": choice,
            "schedule_env_steps": budget,
            "cap": cap,
            "stop": {k: v for k, v in out.stop.items() if k != "checks"},
            "confirmations": [
                (c["env_steps"], c["success_rate"]) for c in out.stop.get("checks", [])
            ],
            "curve": [(p["env_steps"], p["success_rate"]) for p in out.curve],
            "wall_s": round(time.perf_counter() - t, 1),
        }
    )
)
