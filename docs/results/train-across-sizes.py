"""Experiment driver (2026-12-17; not part of the package): CRL-CBAM trained across
team sizes, one World and one Replay per size, the same network updated from each in turn, to
test whether that makes a formation-5 policy transfer zero-shot to formation-10. Not adopted
(docs/lab/larger-teams.md, "Training across team sizes"), so it stays a driver beside the trainer
(`learn.crl_cbam.trainer.train`, whose loop it follows with a list of worlds) rather than an
option of it. Run from the checkout root:

    PYTHONPATH=. .venv/bin/python docs/results/train-across-sizes.py formation-5 7 60000 0 mix7 \
        formation-10,formation-10-6m
"""

import json
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from learn.common import (
    TrainingLoop,
    TrainOutcome,
    explore_step,
    frozen_copy,
    linear_schedule,
    obs_tensors,
    seed_everything,
)
from learn.crl_cbam.params import CrlCbamParams
from learn.crl_cbam.trainer import NAME, QNetwork, QPolicy, _update, load_policy
from learn.files import read_policy
from learn.replay import Replay
from sim.evaluation import evaluate, validation_seeds
from sim.spec import ScenarioSpec, preset
from sim.world import World


def train_mixed(
    spec: ScenarioSpec, sizes: list[int], hp: CrlCbamParams, budget: int, seed: int
) -> TrainOutcome:
    """Env steps count over every size; curve points and keep_best are on `spec` alone."""
    rng = seed_everything(seed)
    specs = [spec] + [replace(spec, n_agents=s) for s in sizes]
    worlds = [World(sp, hp.n_envs, seed=int(rng.integers(2**31))) for sp in specs]
    net = QNetwork(hp)
    target = frozen_copy(net)
    opt = torch.optim.Adam(net.parameters(), lr=hp.lr)
    capacity = max(hp.buffer_size // hp.n_envs, 2) * hp.n_envs
    replays = [
        Replay(sp, capacity, np.random.default_rng([seed, 0x5A, i])) for i, sp in enumerate(specs)
    ]
    explore = np.random.default_rng([seed, 0xE5])
    step = hp.n_envs * len(specs)
    loop = TrainingLoop(
        NAME, spec, budget, step, {}, None, None, weights=net.state_dict, keep_best=hp.keep_best
    )
    obs = [w.observe() for w in worlds]
    while not loop.done:
        eps = linear_schedule(hp.eps_start, hp.eps_end, hp.eps_fraction, loop.env_steps / budget)
        for i, world in enumerate(worlds):
            with torch.no_grad():
                greedy = net(*obs_tensors(obs[i])).argmax(dim=-1).numpy()
            obs[i] = explore_step(world, replays[i], explore, greedy, eps, hp.credit)
        loop.env_steps += step
        if loop.env_steps >= hp.learning_starts:  # one update per buffer: the defaults' ratio
            for sp, replay in zip(specs, replays):
                _update(sp, hp, net, target, opt, replay, loop.env_steps / budget)
                loop.updates += 1
        loop.tick(lambda: QPolicy(net), {})
        net.train()
    return loop.outcome(hp, spec, net.state_dict())


if __name__ == "__main__":
    torch.set_num_threads(1)
    name, sizes_arg, budget, seed, tag, targets = sys.argv[1:7]
    sizes = [int(s) for s in sizes_arg.split(",") if s]
    t0 = time.time()
    out = train_mixed(preset(name), sizes, CrlCbamParams(), int(budget), int(seed))
    policy = load_policy(read_policy(out.policy_blob))
    rec = {
        "tag": tag,
        "preset": name,
        "sizes": sizes,
        "budget": int(budget),
        "seed": int(seed),
        "wall_s": round(time.time() - t0),
        "kept_at": out.kept_at,
        "curve": [(p["env_steps"], p["success_rate"]) for p in out.curve],
    }
    for t in [name, *targets.split(",")]:
        summary = evaluate(policy, preset(t), 30, validation_seeds(30))[0].summary()
        rec[t] = {k: summary[k] for k in ("success_rate", "mean_steps")}
    print(json.dumps(rec))
    with open("train-across-sizes.jsonl", "a") as f:
        f.write(json.dumps(rec) + "\n")
