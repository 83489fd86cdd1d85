"""Experiment driver (2026-12-17; not part of the package): which curve point should a
run keep? Trains crl_cbam at its registry defaults through `learn.training.train`, with a progress
callback that only copies the weights at each learning-curve point, then plays every point's policy
on validation seeds 1e9 + 0 to 139 episode by episode, then replays selection rules on those
episodes and judges each rule's pick on seeds 1e9 + 40 to 139, which no rule reads
(docs/lab/learners.md, "`keep_best` keeps its rule"). The evaluated points of the three runs there
are in keep-best-replay.json beside this file. Run from the checkout root:

    PYTHONPATH=. .venv/bin/python docs/results/keep-best-replay.py train containment-8 100 120000 OUT
    PYTHONPATH=. .venv/bin/python docs/results/keep-best-replay.py evaluate containment-8 OUT
    PYTHONPATH=. .venv/bin/python docs/results/keep-best-replay.py replay docs/results/keep-best-replay.json
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch

from learn.common import Progress, curve_score
from learn.crl_cbam.trainer import load_policy
from learn.files import read_checkpoint, read_policy, write_checkpoint
from learn.training import evaluate, train
from sim import preset
from sim.evaluation import validation_seeds

JUDGE = range(40, 140)
RULES = {
    "best 10-episode point (today's rule)": range(10),
    "best on 20 episodes": range(20),
    "best on 30 episodes": range(30),
    "best on 40 episodes": range(40),
    "best on seeds 10 to 39": range(10, 40),
    "last point": None,
}


def train_run(name: str, seed: int, budget: int, out: Path) -> None:
    snaps = []

    def progress(p: Progress) -> None:
        if p.evaluation is not None and p.policy is not None:
            weights = {k: v.detach().clone() for k, v in p.policy().net.state_dict().items()}
            snaps.append({"env_steps": p.env_steps, "curve": p.evaluation, "state_dict": weights})

    outcome = train(preset(name), "crl_cbam", None, budget, seed, progress)
    out.mkdir(parents=True, exist_ok=True)
    (out / "policy.safetensors").write_bytes(outcome.policy_blob)
    snapshot = write_checkpoint({"snaps": snaps, "kept_at": outcome.kept_at})
    (out / "snaps.safetensors").write_bytes(snapshot)


def evaluate_run(name: str, out: Path) -> dict:
    saved = read_policy((out / "policy.safetensors").read_bytes())
    run = read_checkpoint((out / "snaps.safetensors").read_bytes())
    points = []
    for snap in run["snaps"]:
        policy = load_policy({**saved, "state_dict": snap["state_dict"]})
        result, _ = evaluate(policy, preset(name), 140, validation_seeds(140))
        points.append(
            {
                "env_steps": snap["env_steps"],
                "success": [bool(x) for x in result.success],
                "steps": [int(x) for x in result.steps],
                "rewards": [round(float(x), 5) for x in result.rewards],
            }
        )
    return {"kept_at": run["kept_at"], "points": points}


def pick(points: list[dict], episodes: range | None) -> dict:
    """The point a rule keeps: the best `curve_score` on those episodes, a tie to the later."""
    if episodes is None:
        return points[-1]
    best, best_score = points[0], None
    for p in points:
        idx = list(episodes)
        score = curve_score(
            {
                "success_rate": 100 * float(np.mean(np.array(p["success"])[idx])),
                "mean_steps": float(np.mean(np.array(p["steps"])[idx])),
                "mean_reward": float(np.mean(np.array(p["rewards"])[idx])),
            }
        )
        if best_score is None or score >= best_score:
            best, best_score = p, score
    return best


def replay(runs: dict[str, dict]) -> None:
    def judged(p: dict) -> float:
        return 100 * float(np.mean(np.array(p["success"])[list(JUDGE)]))

    for rule, episodes in RULES.items():
        cells = [(pick(r["points"], episodes), seed) for seed, r in runs.items()]
        shown = ", ".join(
            f"seed {s}: {judged(p):.0f} % ({p['env_steps'] // 1000}k)" for p, s in cells
        )
        print(f"{rule}: {shown}; mean {np.mean([judged(p) for p, _ in cells]):.1f} %")
    best = [max(judged(p) for p in r["points"]) for r in runs.values()]
    print(f"best in hindsight: {', '.join(f'{b:.0f} %' for b in best)}; mean {np.mean(best):.1f} %")


if __name__ == "__main__":
    torch.set_num_threads(1)
    cmd = sys.argv[1]
    if cmd == "train":
        train_run(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5]))
    elif cmd == "evaluate":
        print(json.dumps(evaluate_run(sys.argv[2], Path(sys.argv[3]))))
    else:
        replay(json.loads(Path(sys.argv[2]).read_text())["runs"])
