"""Cognitive evaluation: a score with its uncertainty from several restarts.

Per restart, success rate comes first, then steps, then reward, folded into one number whose
terms cannot outrank the term before them: one more successful episode in 1000 outweighs any
gain in steps, and steps outweigh reward. Across restarts the score is a mean with a standard
error; a challenger replaces an incumbent only when its lower bound clears the incumbent's
mean, so a single lucky seed never wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

# Standard error assumed for one restart, whose spread cannot be measured (score units).
PRIOR_STD = 0.1
CONFIDENCE_Z = 1.0


def restart_score(metrics: dict[str, Any], max_steps: int) -> float:
    success = metrics["success_rate"] / 100.0
    steps = 1.0 - min(metrics["mean_steps"], max_steps) / max_steps
    reward = 1.0 + max(min(metrics["mean_reward"], 0.0), -2.0) / 2.0
    return success + 1e-3 * steps + 1e-5 * reward


@dataclass(frozen=True)
class Score:
    mean: float
    std: float
    restarts: int

    @property
    def sem(self) -> float:
        spread = self.std if self.restarts > 1 else PRIOR_STD
        return max(spread, 1e-6) / math.sqrt(self.restarts)

    @property
    def lower(self) -> float:
        return self.mean - CONFIDENCE_Z * self.sem

    def to_dict(self) -> dict[str, float]:
        return {"mean": self.mean, "std": self.std, "restarts": self.restarts, "lower": self.lower}


def score(per_restart: Sequence[dict[str, Any]], max_steps: int) -> Score:
    values = [restart_score(m, max_steps) for m in per_restart]
    if not values:
        return Score(0.0, 0.0, 0)
    mean = sum(values) / len(values)
    var = sum((v - mean) ** 2 for v in values) / (len(values) - 1) if len(values) > 1 else 0.0
    return Score(mean, math.sqrt(var), len(values))


def beats(challenger: Score, incumbent: Score) -> tuple[bool, str]:
    """Whether the challenger should replace the incumbent, and why (recorded with the case)."""
    if challenger.lower > incumbent.mean:
        return True, (
            f"challenger's lower bound {challenger.lower:.4f} (mean {challenger.mean:.4f} over "
            f"{challenger.restarts} restart(s)) clears the incumbent's mean {incumbent.mean:.4f}"
        )
    if challenger.mean > incumbent.mean:
        return False, (
            f"challenger's mean {challenger.mean:.4f} is higher than {incumbent.mean:.4f} but its "
            f"lower bound {challenger.lower:.4f} is not: not enough evidence over {challenger.restarts} restart(s)"
        )
    return False, f"challenger's mean {challenger.mean:.4f} does not beat the incumbent's {incumbent.mean:.4f}"


def aggregate(per_restart: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and spread over restarts of every protocol metric."""
    out: dict[str, dict[str, float]] = {}
    keys = ("success_rate", "mean_steps", "mean_reward", "collisions", "final_distance")
    for key in keys:
        vals = [float(m[key]) for m in per_restart if key in m]
        if not vals:
            continue
        mean = sum(vals) / len(vals)
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
        out[key] = {"mean": mean, "std": std, "min": min(vals), "max": max(vals)}
    return out
