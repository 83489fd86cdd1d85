"""Cognitive scoring: a score with its uncertainty from several restarts (the evaluation protocol
itself is sim.evaluation).

Per restart, success rate comes first, then steps, then reward, folded into one number whose
terms cannot outrank the term before them: one more successful episode in 1000 outweighs any
gain in steps, and steps outweigh reward. Across restarts the score is a mean with a standard
error (shrunk towards a cautious prior); a challenger replaces an incumbent only when it has at
least MIN_RESTARTS restarts and its lower bound clears the incumbent's mean, so a single lucky
seed never wins. An incumbent that was lucky is caught by re-testing it: its new restarts are
pooled with the old ones (`Score.pooled`), which lowers its mean for challengers to clear.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

# The spread assumed for a configuration before it is measured, as PRIOR_WEIGHT pseudo-restarts
# mixed into the measured variance. Success rates of one configuration over seeds routinely span
# most of [0, 1] in RL, so 0.25 (half the largest possible std) is a cautious prior; it keeps two
# restarts that happen to agree from claiming a near-zero uncertainty.
PRIOR_STD = 0.25
PRIOR_WEIGHT = 1.0
CONFIDENCE_Z = 1.0
# A challenger with fewer restarts never replaces an incumbent, however high it scored: one lucky
# seed never wins.
MIN_RESTARTS = 2
# restart_score's best: every term at its best (all episodes succeed in no steps at no cost). A
# score, a mean of these, lies in [0, SCORE_MAX]; an imported one is checked against it.
SCORE_MAX = 1.0 + 1e-3 + 1e-5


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
        """Standard error of the mean, the measured variance shrunk towards the prior."""
        n = self.restarts
        if n < 1:
            return math.inf
        var = ((n - 1) * self.std**2 + PRIOR_WEIGHT * PRIOR_STD**2) / (n - 1 + PRIOR_WEIGHT)
        return math.sqrt(var / n)

    @property
    def lower(self) -> float:
        return self.mean - CONFIDENCE_Z * self.sem

    def pooled(self, other: Score) -> Score:
        """The evidence of both, as if every restart had been one sample (exact for mean and std)."""
        n = self.restarts + other.restarts
        if not self.restarts or not other.restarts:
            return other if not self.restarts else self
        mean = (self.restarts * self.mean + other.restarts * other.mean) / n
        ss = (
            (self.restarts - 1) * self.std**2
            + (other.restarts - 1) * other.std**2
            + self.restarts * other.restarts / n * (self.mean - other.mean) ** 2
        )
        return Score(mean, math.sqrt(ss / (n - 1)), n)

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
    said = f"challenger {challenger.mean:.4f} (lower bound {challenger.lower:.4f}, {challenger.restarts} restart(s))"
    if challenger.mean <= incumbent.mean:
        return False, f"{said} does not beat the incumbent's mean {incumbent.mean:.4f}"
    if challenger.restarts < MIN_RESTARTS:
        return (
            False,
            f"{said} is higher than the incumbent's {incumbent.mean:.4f} but rests on fewer than {MIN_RESTARTS} restarts",
        )
    if challenger.lower > incumbent.mean:
        return True, f"{said} clears the incumbent's mean {incumbent.mean:.4f} with its lower bound"
    return False, (
        f"{said} is higher than the incumbent's {incumbent.mean:.4f} but its lower bound is not: "
        "not enough evidence yet"
    )


def pool_metrics(a: dict[str, Any], n_a: int, b: dict[str, Any], n_b: int) -> dict[str, Any]:
    """Aggregated metrics of two results over n_a and n_b restarts, as if they were one result."""
    out: dict[str, Any] = {}
    for key in a.keys() & b.keys():
        x, y = a[key], b[key]
        if not (
            isinstance(x, dict) and isinstance(y, dict) and {"mean", "std"} <= x.keys() & y.keys()
        ):
            continue
        s = Score(x["mean"], x["std"], n_a).pooled(Score(y["mean"], y["std"], n_b))
        out[key] = {
            "mean": s.mean,
            "std": s.std,
            "min": min(
                x["min"] if "min" in x else x["mean"], y["min"] if "min" in y else y["mean"]
            ),
            "max": max(
                x["max"] if "max" in x else x["mean"], y["max"] if "max" in y else y["mean"]
            ),
        }
    return out


def aggregate(per_restart: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean and spread over restarts of every protocol metric."""
    out: dict[str, dict[str, float]] = {}
    keys = ("success_rate", "mean_steps", "mean_reward", "collisions", "final_distance")
    for key in keys:
        vals = [float(m[key]) for m in per_restart if key in m]
        if not vals:
            continue
        mean = sum(vals) / len(vals)
        std = (
            math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1))
            if len(vals) > 1
            else 0.0
        )
        out[key] = {"mean": mean, "std": std, "min": min(vals), "max": max(vals)}
    return out
