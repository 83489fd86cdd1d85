"""The stop rule on real training runs: a target met stops early, a plateau stops an unreachable
target, both resume exactly from a checkpoint taken mid-run, and a policy that already meets the
target is kept without training (recall)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from learn.common import (
    BUDGET_SPENT,
    PLATEAU,
    RECALLED,
    TARGET_MET,
    Cancelled,
    StopRule,
    plateaued,
)
from learn.files import read_policy
from learn.training import train
from sim import preset
from tests.conftest import TINY_HP, MemoryCheckpoint

# Two agents around one landmark on a small, empty map, a metre of tolerance: solvable in a few
# hundred env steps.
EASY = dataclasses.replace(
    preset("formation-5"), n_agents=2, map_size=1.5, success_threshold=1.0, n_obstacles=0
)
# Five agents on a 10 m map at the smallest learning rate: nothing is learnt in 2,000 env steps.
HARD = dataclasses.replace(preset("formation-5"), map_size=10.0)
SLOW = TINY_HP | {"lr": 1e-5}
BUDGET = 2000


def _weights(blob: bytes) -> list[torch.Tensor]:
    return list(read_policy(blob)["state_dict"].values())


def _resumed(spec, hp, rule: StopRule):  # type: ignore[no-untyped-def]
    """The run interrupted after its first checkpoint, then resumed from it."""
    ckpt = MemoryCheckpoint()

    def crash_after_first_checkpoint(_) -> None:  # type: ignore[no-untyped-def]
        if ckpt.saves >= 1:
            raise Cancelled()

    with pytest.raises(Cancelled):
        train(spec, "crl_cbam", hp, BUDGET, 1, crash_after_first_checkpoint, ckpt, stop=rule)
    return train(spec, "crl_cbam", hp, BUDGET, 1, checkpoint=ckpt, stop=rule)


def test_a_target_met_stops_the_run_early_and_resumes_exactly() -> None:
    rule = StopRule(success_rate=85.0)
    full = train(EASY, "crl_cbam", TINY_HP, BUDGET, seed=1, stop=rule)
    assert full.stop["reason"] == TARGET_MET
    assert full.env_steps == full.stop["env_steps"] < BUDGET
    confirmed = full.stop["checks"][-1]
    # confirmed on fresh episodes, never fewer than 30
    assert confirmed["met"] and confirmed["episodes"] == 30
    assert confirmed["success_rate"] >= 85.0
    assert full.curve[-1]["env_steps"] == full.env_steps
    resumed = _resumed(EASY, TINY_HP, rule)
    assert 0 < resumed.resumed_from < full.env_steps
    assert resumed.stop == full.stop
    assert all(
        torch.equal(a, b) for a, b in zip(_weights(full.policy_blob), _weights(resumed.policy_blob))
    )


def test_an_unreachable_target_stops_on_the_plateau_and_resumes_exactly() -> None:
    """Flat at 0 %: within the schedules' budget that is how runs start, so the run goes on; past
    it, with nothing gained, the plateau stops it before its cap."""
    rule = StopRule(success_rate=90.0, patience=3, cap=2 * BUDGET)
    full = train(HARD, "crl_cbam", SLOW, BUDGET, seed=1, stop=rule)
    assert full.stop["reason"] == PLATEAU
    assert BUDGET <= full.env_steps < 2 * BUDGET
    assert all(p["success_rate"] < 90.0 for p in full.curve)
    resumed = _resumed(HARD, SLOW, rule)
    assert resumed.resumed_from > 0
    assert resumed.stop == full.stop and resumed.env_steps == full.env_steps
    assert all(
        torch.equal(a, b) for a, b in zip(_weights(full.policy_blob), _weights(resumed.policy_blob))
    )


def test_without_a_target_the_run_takes_its_budget_and_a_cap_lets_it_run_on() -> None:
    plain = train(HARD, "crl_cbam", SLOW, 800, seed=1)
    assert plain.stop["reason"] == BUDGET_SPENT and plain.env_steps == 800
    longer = train(HARD, "crl_cbam", SLOW, 800, seed=1, stop=StopRule(cap=1200))
    assert longer.stop["reason"] == BUDGET_SPENT and longer.env_steps == 1200


def test_a_policy_that_meets_the_target_is_recalled_without_training() -> None:
    solved = train(EASY, "crl_cbam", TINY_HP, BUDGET, seed=1, stop=StopRule(success_rate=85.0))
    again = train(
        EASY,
        "crl_cbam",
        TINY_HP,
        BUDGET,
        seed=2,
        warm_start=solved.policy_blob,
        stop=StopRule(success_rate=85.0),
    )
    assert again.stop["reason"] == RECALLED and again.env_steps == 0 and again.updates == 0
    assert again.stop["checks"][0]["at"] == "start" and again.stop["checks"][0]["met"]
    assert all(
        torch.equal(a, b) for a, b in zip(_weights(solved.policy_blob), _weights(again.policy_blob))
    )
    # the same policy against a target it does not meet: it trains
    trained = train(
        HARD,
        "crl_cbam",
        SLOW,
        400,
        seed=2,
        warm_start=solved.policy_blob,
        stop=StopRule(success_rate=90.0),
    )
    assert trained.stop["checks"][0]["at"] == "start" and not trained.stop["checks"][0]["met"]
    assert trained.env_steps > 0 and trained.updates > 0


def _points(*rates: float, every: int = 100) -> list[dict[str, float]]:
    return [{"env_steps": every * (i + 1), "success_rate": r} for i, r in enumerate(rates)]


def test_the_plateau_rule() -> None:
    # no gain over the last 3 points and nothing gained at all: a flat start while the schedules
    # run, a plateau once they are spent
    assert not plateaued(_points(0, 0, 0, 0), 90, 3, left=10_000)
    assert plateaued(_points(0, 0, 0, 0), 90, 3, left=10_000, schedules_done=True)
    # risen, then flat with the mean rate too slow for what is left: stop while schedules run
    assert plateaued(_points(0, 10, 10, 10, 10), 90, 3, left=1000)
    # a new best within the last 3 points: go on
    assert not plateaued(_points(0, 10, 20, 30), 90, 3, left=10_000)
    # flat for 3 points, but the run's mean rate over what is left could close the gap
    assert not plateaued(_points(0, 60, 60, 60, 60), 90, 3, left=10_000)
    # flat, and the same mean rate cannot close the gap in the 100 env steps left
    assert plateaued(_points(0, 60, 60, 60, 60), 90, 3, left=100)
    # too few points to judge
    assert not plateaued(_points(0, 0, 0), 90, 3, left=0)
