"""The budget cognitive control proposes (app/library/budgets.py) on real PostgreSQL, each test
in a rolled-back transaction from an empty library: the scenario's size with no neighbour, a
neighbour's record of reaching the target, the cap the service and the user set, and the target
an `auto` job gets."""

from __future__ import annotations

from typing import Any

import pytest

from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.library import budgets
from app.models import Run, RunStatus
from app.settings import get_settings
from tests.test_transfer import FIVE, solved


def _job(**body: Any) -> JobIn:
    return JobIn.model_validate({"task": {"kind": "formation", "n_agents": 7}, **body})


def _record(db: Any, case_job_id: str, steps: list[int | None], target: float = 95.0) -> None:
    """The incumbent job's runs: each reached the target at these env steps (None: never)."""
    for run, at in zip(
        db.query(Run).filter(Run.job_id == case_job_id).order_by(Run.restart), steps
    ):
        run.status = RunStatus.SUCCEEDED
        run.env_steps = 40_000
        run.curve = [
            {"env_steps": s, "success_rate": 100.0 if at is not None and s >= at else 50.0}
            for s in range(4000, 40_001, 4000)
        ]
    db.flush()


def test_an_empty_library_proposes_from_the_scenarios_size(lib) -> None:
    job = jobs.create_job(lib, _job().submission())
    sel = job.selection
    assert sel["target"]["success_rate"] == budgets.DEFAULT_TARGET
    assert sel["target"]["source"] == "default"
    proposal = sel["budget"]
    expected = budgets.size_fit("formation", 7)
    assert proposal["source"] == "size" and proposal["expected_env_steps"] == round(expected)
    assert proposal["env_steps"] >= expected
    assert proposal["cap"] == pytest.approx(budgets.MARGIN * proposal["env_steps"], rel=0.05)
    assert "size fit" in proposal["why"] and sel["why"]["budget"] == proposal["why"]
    assert {"algorithm", "hyperparameters", "warm_start", "target", "budget"} <= set(sel["why"])
    # the job's columns: the cap, the schedules' budget and the stop rule
    assert job.budget_env_steps == proposal["cap"]
    assert job.schedule_env_steps == proposal["env_steps"]
    assert job.target == {"success_rate": 95.0, "confirm_episodes": 30, "patience": 4}
    # containment at 8 agents: the fit through the presets' measured 60,000
    assert budgets.size_fit("containment", 8) == 60_000
    assert budgets.size_fit("formation", 5) == 32_000


def test_one_neighbour_with_a_record_sets_the_budget(lib, blob) -> None:
    case, policy = solved(lib, FIVE, blob, mean=1.0)
    _record(lib, policy.job_id, [8000, 12000, 12000])
    job = jobs.create_job(lib, _job(warm_start="never").submission())
    proposal = job.selection["budget"]
    assert proposal["source"] == "case", proposal["why"]
    scale = budgets.size_fit("formation", 7) / budgets.size_fit("formation", 5)
    # the slowest restart's 12,000 env steps, scaled from 5 to 7 agents
    assert proposal["expected_env_steps"] == round(12000 * scale)
    assert case.id in proposal["why"] and "slowest of 3 restart(s)" in proposal["why"]
    assert proposal["records"][0]["case_id"] == case.id
    # a fine-tuned job with only this cold record: the cold record bounds it
    warm = jobs.create_job(lib, _job().submission())
    assert warm.selection["warm_start"] is not None
    assert warm.selection["budget"]["source"] == "case"
    assert "the cold one bounds it" in warm.selection["budget"]["why"]


def test_a_neighbour_whose_restarts_did_not_all_reach_the_target_is_no_record(lib, blob) -> None:
    _, policy = solved(lib, FIVE, blob, mean=0.6)
    _record(lib, policy.job_id, [8000, None, 12000])
    proposal = jobs.create_job(lib, _job(warm_start="never").submission()).selection["budget"]
    assert proposal["source"] == "size"


def test_a_proposal_over_the_service_cap_is_capped_and_says_so(lib, monkeypatch) -> None:
    monkeypatch.setattr(get_settings(), "max_env_steps", 20_000)
    proposal = jobs.create_job(lib, _job().submission()).selection["budget"]
    assert proposal["cap"] == 20_000 and proposal["env_steps"] <= 20_000
    assert proposal["capped_by"] == "COGRL_MAX_ENV_STEPS"
    assert "capped at 20,000 env steps (COGRL_MAX_ENV_STEPS)" in proposal["why"]


def test_the_users_budget_is_a_cap_and_without_a_target_the_whole_budget(lib) -> None:
    capped = jobs.create_job(lib, _job(budget={"env_steps": 5000}).submission())
    assert capped.budget_env_steps == 5000
    assert capped.schedule_env_steps == 5000  # below the expected steps: the schedules fit it
    assert "the user's budget of 5,000 env steps is the cap" in capped.selection["budget"]["why"]
    roomy = jobs.create_job(lib, _job(budget={"env_steps": 500_000}).submission())
    assert roomy.budget_env_steps == 500_000
    assert roomy.schedule_env_steps == roomy.selection["budget"]["env_steps"] < 500_000
    named = jobs.create_job(
        lib, _job(algorithm="crl_cbam", budget={"env_steps": 3000}).submission()
    )
    assert named.target is None and named.selection["target"] is None
    assert named.budget_env_steps == named.schedule_env_steps == 3000
    assert named.selection["budget"]["source"] == "user"
    off = jobs.create_job(lib, _job(target="none", budget={"env_steps": 3000}).submission())
    assert off.target is None and off.schedule_env_steps == 3000
    mine = jobs.create_job(lib, _job(target={"success_rate": 80, "patience": 6}).submission())
    assert mine.target == {"success_rate": 80.0, "confirm_episodes": 30, "patience": 6}
    assert mine.selection["target"]["source"] == "user"


def test_targets_and_budgets_are_refused_by_field(client) -> None:
    base = {"task": {"kind": "formation", "n_agents": 5}}
    for target, field, limit in [
        ({"success_rate": 0}, "success_rate", "greater than 0"),
        ({"success_rate": 101}, "success_rate", "less than or equal to 100"),
        (
            {"success_rate": 90, "confirm_episodes": 10},
            "confirm_episodes",
            "greater than or equal to 30",
        ),
    ]:
        r = client.post("/v1/jobs", json={**base, "target": target})
        assert r.status_code == 422, r.text
        assert field in r.text and limit in r.text
    r = client.post("/v1/recommendations", json={**base, "budget": {"env_steps": 4000}})
    assert r.status_code == 200, r.text
    rec = r.json()
    assert rec["budget"]["cap"] == 4000 and rec["target"]["success_rate"] == 95.0
    assert "budget" not in rec["ignored"]
    r = client.post("/v1/recommendations", json=base)
    assert r.json()["budget"]["source"] in ("size", "case")


def test_steps_to_target_prefers_the_confirmed_stop() -> None:
    run = Run(
        curve=[{"env_steps": 1000, "success_rate": 100.0}],
        progress={"stop": {"reason": "target_met", "env_steps": 3000, "target": 95.0}},
    )
    assert budgets.steps_to_target(run, 95.0) == 3000
    assert budgets.steps_to_target(run, 99.0) == 1000  # confirmed for a lower target only
    assert budgets.steps_to_target(Run(curve=[], progress={}), 95.0) is None


def test_containment_scenarios_use_their_own_fit(lib) -> None:
    body = JobIn.model_validate({"task": {"kind": "containment", "n_agents": 8, "n_landmarks": 2}})
    proposal = jobs.create_job(lib, body.submission()).selection["budget"]
    assert proposal["expected_env_steps"] == 60_000
    assert proposal["cap"] == 90_000 and proposal["source"] == "size"
