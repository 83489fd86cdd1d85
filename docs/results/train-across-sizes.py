"""Experiment driver (issue 11, 2026-12-17; not part of the package): CRL-CBAM trained across
team sizes, one World and one Replay per size, the same network updated from each in turn, to
test whether that makes a formation-5 policy transfer zero-shot to formation-10. Not adopted
(docs/decisions.md, "Training across team sizes"). Run from the checkout root:

    PYTHONPATH=. .venv/bin/python docs/results/train-across-sizes.py formation-5 7 60000 0 mix7 \
        formation-10,formation-10-6m
"""
import json, sys, time
from dataclasses import replace
import numpy as np, torch
torch.set_num_threads(1)
from learn.common import *
from learn.common import TrainingLoop, WorldState, RngState
from learn.crl_cbam.trainer import QNetwork, QPolicy, _update, NAME
from learn.crl_cbam.params import CrlCbamParams
from learn.replay import Replay
from sim.spec import preset
from sim.world import World
from sim.evaluation import evaluate, validation_seeds

def train_mixed(spec, sizes, hp, budget, seed):
    rng = seed_everything(seed)
    specs = [spec] + [replace(spec, n_agents=s) for s in sizes]
    worlds = [World(sp, hp.n_envs, seed=int(rng.integers(2**31))) for sp in specs]
    net = QNetwork(hp); target = frozen_copy(net)
    opt = torch.optim.Adam(net.parameters(), lr=hp.lr)
    replays = [Replay(sp, max(hp.buffer_size // hp.n_envs, 2) * hp.n_envs, np.random.default_rng([seed, 0x5A, i])) for i, sp in enumerate(specs)]
    explore = np.random.default_rng([seed, 0xE5])
    loop = TrainingLoop(NAME, spec, budget, hp.n_envs * len(specs), {}, None, None, weights=net.state_dict, keep_best=hp.keep_best)
    obs = [w.observe() for w in worlds]
    while not loop.done:
        eps = linear_schedule(hp.eps_start, hp.eps_end, hp.eps_fraction, loop.env_steps / budget)
        for i, w in enumerate(worlds):
            with torch.no_grad():
                greedy = net(*obs_tensors(obs[i])).argmax(dim=-1).numpy()
            obs[i] = explore_step(w, replays[i], explore, greedy, eps, hp.credit)
        loop.env_steps += hp.n_envs * len(specs)
        if loop.env_steps >= hp.learning_starts:
            for i, sp in enumerate(specs):
                _update(sp, hp, net, target, opt, replays[i], loop.env_steps / budget)
                loop.updates += 1
        loop.tick(lambda: QPolicy(net), {})
        net.train()
    return loop.outcome(hp, spec, net.state_dict()), net

if __name__ == "__main__":
    name, sizes, budget, seed, tag = sys.argv[1], [int(s) for s in sys.argv[2].split(",") if s], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
    targets = sys.argv[6].split(",")
    hp = CrlCbamParams()
    t0 = time.time()
    out, net = train_mixed(preset(name), sizes, hp, budget, seed)
    wall = time.time() - t0
    from learn.common import loads
    from learn.crl_cbam.trainer import load_policy
    pol = load_policy(loads(out.policy_blob))
    rec = {"tag": tag, "preset": name, "sizes": sizes, "budget": budget, "seed": seed, "wall_s": round(wall), "kept_at": out.kept_at,
           "curve": [(p["env_steps"], p["success_rate"]) for p in out.curve]}
    for t in [name] + targets:
        r, _ = evaluate(pol, preset(t), 30, validation_seeds(30))
        s = r.summary(); rec[t] = {k: s[k] for k in ("success_rate", "mean_steps") if k in s}
    print(json.dumps(rec)); open("train-across-sizes.jsonl", "a").write(json.dumps(rec) + "\n")
