"""Experiment driver (2026-12-17 night; not part of the package): does averaging a
run's last policies make containment-8's greedy action steadier? The diagnosis found the near
misses' action values within 0.02 of each other, and the target network's weights (an average
over about 100 updates) gained 18 points. This goes further on one saved run
(`keep-best-replay.py train`, which keeps the weights of every curve point): every point alone,
then the Q-values of the last K points averaged at each step, and their weights averaged into
one network, each played on validation seeds 1e9 + 0 to 139 and judged on 1e9 + 40 to 139 as
keep-best-replay.json. Run from the checkout root:

    PYTHONPATH=. .venv/bin/python docs/results/c8-ensemble.py OUT   # OUT of keep-best-replay.py train
"""

import importlib.util
import json
import sys
from pathlib import Path

import torch

from learn.crl_cbam.trainer import QPolicy, load_policy
from learn.files import read_checkpoint, read_policy


def _variants():  # type: ignore[no-untyped-def]
    """c8-variants.py beside this file (its name is no module name), for its `judge`."""
    path = Path(__file__).with_name("c8-variants.py")
    spec = importlib.util.spec_from_file_location("c8_variants", path)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


class QEnsemble:
    """Greedy actions on the mean of several Q-networks' values."""

    def __init__(self, policies: list[QPolicy]) -> None:
        self.policies = policies

    def reset(self, batch_size: int) -> None:
        pass

    def act(self, obs, state=None):  # type: ignore[no-untyped-def]
        q = torch.stack([p.q_values(obs) for p in self.policies]).mean(dim=0)
        return q.argmax(dim=-1).numpy()


def main(out: Path) -> None:
    torch.set_num_threads(1)
    judged = _variants().judge
    saved = read_policy((out / "policy.safetensors").read_bytes())
    run = read_checkpoint((out / "snaps.safetensors").read_bytes())
    snaps = run["snaps"]
    policies = [load_policy({**saved, "state_dict": s["state_dict"]}) for s in snaps]
    rows = {}
    for s, p in zip(snaps, policies):
        rows[f"point {s['env_steps']}"] = judged(p)
    for k in (2, 3, 5):
        rows[f"Q mean of last {k}"] = judged(QEnsemble(policies[-k:]))
        mean_sd = {
            name: torch.stack([s["state_dict"][name].float() for s in snaps[-k:]]).mean(dim=0)
            for name in snaps[-1]["state_dict"]
        }
        rows[f"weights mean of last {k}"] = judged(load_policy({**saved, "state_dict": mean_sd}))
    rows["kept_at"] = run["kept_at"]
    (out / "ensemble.json").write_text(json.dumps(rows))
    for name, r in rows.items():
        if isinstance(r, dict):
            print(f"{name}: {r['judge_40_139']:.0f} % ({r['steps_judge']:.1f} steps)")
    print("kept_at", run["kept_at"])


if __name__ == "__main__":
    main(Path(sys.argv[1]))
