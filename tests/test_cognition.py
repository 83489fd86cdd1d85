"""Cognitive control, evaluation and curation on real PostgreSQL, each test in a rolled-back transaction
that starts from an empty library."""

from __future__ import annotations

import json
import uuid
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from typer.testing import CliRunner

from app.db import session_factory
from app.jobs import service as jobs
from app.library import curation, exchange
from app.library.control import select_configuration
from app.library.features import FEATURES, extract
from app.library.schemas import Selection
from app.library.scoring import MIN_RESTARTS, Score, beats
from app.library.service import file_result
from app.models import Case, CaseResult, Cycle, Job
from app.scenarios import service as specs
from app.self_learning import service as self_learning
from app.self_learning.schemas import CycleIn
from learn import registry
from sim.spec import ScenarioSpec
from tests.conftest import create_database, drop_database, user_selection
from worker.cli import cli

FORMATION = ScenarioSpec(kind="formation", n_agents=5, n_landmarks=1, map_size=3.0)
CONTAINMENT = ScenarioSpec(kind="containment", n_agents=8, n_landmarks=2, map_size=3.0)


def file(
    db: Any,
    spec: ScenarioSpec,
    *,
    mean: float,
    std: float = 0.02,
    restarts: int = 3,
    algorithm: str = "crl_cbam",
    hp: dict[str, Any] | None = None,
    budget: int = 1000,
) -> CaseResult:
    """A result filed through the library's own path: a job row, then file_result."""
    hp = registry.parse(algorithm, hp).model_dump()
    selection = user_selection(spec, hp, algorithm)
    job = jobs.insert_job(
        db,
        spec_row=specs.store(db, spec),
        selection=selection,
        budget_env_steps=budget,
        restarts=restarts,
        seed=0,
        eval_episodes=3,
        purpose="online",
    )
    return file_result(db, job, Score(mean, std, restarts), {"success_rate": {"mean": 100 * mean}})


def case_of(db: Any, result: CaseResult) -> Case:
    case = db.get(Case, result.case_id)
    db.refresh(case)
    return case


def test_features_are_documented_and_finite() -> None:
    f = extract(CONTAINMENT)
    assert list(f) == list(FEATURES) and all(FEATURES[n] for n in f)
    assert f["containment"] == 1.0 and f["log_k"] == 2.0 and all(v == v for v in f.values())


def test_nearest_case_wins_with_provenance(lib) -> None:
    near = case_of(lib, file(lib, FORMATION, mean=0.5, hp={"lr": 1e-3}))
    file(lib, CONTAINMENT, mean=0.9, hp={"lr": 2e-4})
    sel = select_configuration(lib, FORMATION.replace(map_size=3.3))
    assert sel.source == "case" and sel.neighbours[0].case_id == near.id
    assert sel.hyperparameters["lr"] == 1e-3
    assert 0 < sel.neighbours[0].distance <= sel.match_radius and 0 < sel.confidence < 1
    assert "log_map" in sel.weights and sel.library_size == 2
    assert sel.portfolio[0].case_id == near.id
    # A better case filed a moment later is seen at once: the matcher refreshes on the library's token.
    better = case_of(lib, file(lib, FORMATION.replace(seed=1), mean=0.95, hp={"lr": 3e-3}))
    sel = select_configuration(lib, FORMATION.replace(map_size=3.3))
    assert sel.hyperparameters["lr"] == 3e-3 and sel.portfolio[0].case_id == better.id
    assert {n.case_id for n in sel.neighbours} >= {near.id, better.id}


def test_far_query_or_empty_library_falls_back_to_the_default_portfolio(lib) -> None:
    sel = select_configuration(lib, FORMATION)
    assert sel.source == "default" and "no active case" in sel.reason and sel.confidence == 0.0
    assert [p.algorithm for p in sel.portfolio] == sorted(
        registry.ALGORITHMS, key=lambda a: a != "crl_cbam"
    )
    assert sel.hyperparameters == registry.get(sel.algorithm).defaults()
    file(lib, FORMATION, mean=0.9)
    far = ScenarioSpec(kind="containment", n_agents=40, n_landmarks=4, map_size=12.0)
    sel = select_configuration(lib, far)
    assert sel.source == "default" and "beyond" in sel.reason
    assert sel.neighbours and sel.neighbours[0].distance > sel.match_radius


def test_user_choices_override_and_are_recorded(lib, client) -> None:
    file(lib, FORMATION, mean=0.9, hp={"lr": 1e-3, "gamma": 0.9})
    sel = select_configuration(lib, FORMATION, "auto", {"lr": 5e-3})
    assert (
        sel.source == "case"
        and sel.hyperparameters["lr"] == 5e-3
        and sel.hyperparameters["gamma"] == 0.9
    )
    assert sel.user_overrides == ["lr"] and "the user set lr" in sel.reason
    sel = select_configuration(lib, FORMATION, "crl_cbam", None)
    assert sel.source == "user" and sel.hyperparameters == registry.get("crl_cbam").defaults()
    body = {"preset": "formation-5", "hyperparameters": {"warp_drive": 1}}
    resp = client.post("/v1/recommendations", json=body)
    assert resp.status_code == 422 and "hyperparameters.warp_drive" in resp.json()["message"]


@given(
    st.floats(0, 1),
    st.floats(0, 0.5),
    st.integers(1, 8),
    st.floats(0, 1),
    st.floats(0, 0.5),
    st.integers(1, 8),
)
def test_a_challenger_wins_only_with_a_higher_mean_and_enough_restarts(
    m1, s1, n1, m2, s2, n2
) -> None:
    won, why = beats(Score(m1, s1, n1), Score(m2, s2, n2))
    assert why
    if won:
        assert m1 > m2 and n1 >= MIN_RESTARTS and Score(m1, s1, n1).lower > m2


def test_a_worse_result_never_replaces_a_better_one(lib) -> None:
    first = file(lib, FORMATION, mean=0.8, hp={"lr": 1e-3})
    assert first.outcome == "first"
    worse = file(lib, FORMATION, mean=0.5, hp={"lr": 2e-3})
    lucky = file(lib, FORMATION, mean=1.0, restarts=1, hp={"lr": 4e-3})
    case = case_of(lib, first)
    assert (worse.outcome, lucky.outcome) == ("kept_incumbent", "kept_incumbent")
    assert "fewer than 2 restarts" in lucky.reason
    assert case.hyperparameters["lr"] == 1e-3 and case.best_result_id == first.id
    better = file(lib, FORMATION, mean=0.99, std=0.01, hp={"lr": 3e-3})
    case = case_of(lib, first)
    assert better.outcome == "replaced" and "clears" in better.reason
    assert case.hyperparameters["lr"] == 3e-3 and case.score == pytest.approx(0.99)
    history = lib.scalars(select(CaseResult).where(CaseResult.case_id == case.id)).all()
    assert {r.id for r in history} == {first.id, worse.id, lucky.id, better.id}
    assert all(
        r.provenance["purpose"] == "online" and r.provenance["job_id"] == r.job_id for r in history
    )


def test_a_lucky_incumbent_is_caught_by_a_retest_and_the_history_is_recalled(lib) -> None:
    lucky = file(lib, FORMATION, mean=0.9, restarts=1, hp={"lr": 1e-3})
    steady = file(lib, FORMATION, mean=0.6, std=0.05, hp={"lr": 2e-3})
    assert steady.outcome == "kept_incumbent"
    retest = file(lib, FORMATION, mean=0.3, std=0.05, hp={"lr": 1e-3})
    case = case_of(lib, lucky)
    assert retest.outcome == "retested" and "recalled from the history" in retest.reason
    assert case.hyperparameters["lr"] == 2e-3 and case.best_result_id == steady.id


def test_a_promising_challenger_is_run_again_until_its_evidence_decides(lib) -> None:
    from app.library import proposals

    incumbent = file(lib, FORMATION, mean=0.5, std=0.02, restarts=4)
    near = file(lib, FORMATION, mean=0.6, std=0.1, restarts=2, hp={"lr": 1e-3})
    file(lib, FORMATION, mean=0.55, std=0.1, restarts=2, hp={"lr": 2e-3})  # above, not the best
    file(lib, FORMATION, mean=0.4, std=0.1, restarts=2, hp={"lr": 3e-3})  # below: forgotten
    assert near.outcome == "kept_incumbent" and "not enough evidence" in near.reason
    case = case_of(lib, incumbent)

    def proposed() -> list[proposals.Proposal]:
        return proposals.propose(lib, case, count=3, budget_env_steps=1000, fixed={}, seed=0)

    first = proposed()[0]
    assert first.source == "intensify" and first.hyperparameters["lr"] == 1e-3
    assert f"result {near.id}'s configuration again" in first.why
    # At another budget the same configuration is another one: nothing to intensify there.
    other = proposals.propose(lib, case, count=3, budget_env_steps=2000, fixed={}, seed=0)
    assert "intensify" not in [p.source for p in other]

    # Its new restarts pool with the old ones, and the pooled evidence clears the incumbent.
    again = file(lib, FORMATION, mean=0.62, std=0.05, restarts=2, hp={"lr": 1e-3})
    case = case_of(lib, incumbent)
    assert again.outcome == "replaced" and "pooled with 2 earlier restart(s)" in again.reason
    assert case.best_result_id == again.id and case.restarts == 4
    # Now the incumbent itself: the runner-up (2e-3 at 0.55) is below its mean, so no intensify.
    assert "intensify" not in [p.source for p in proposed()]


def test_intensification_stops_at_its_cap(lib) -> None:
    from app.library import proposals

    incumbent = file(lib, FORMATION, mean=0.5, std=0.3, restarts=proposals.INTENSIFY_UP_TO)

    def sources() -> list[str]:
        case = case_of(lib, incumbent)
        got = proposals.propose(lib, case, count=3, budget_env_steps=1000, fixed={}, seed=0)
        return [p.source for p in got]

    for _ in range(proposals.INTENSIFY_UP_TO // 2 - 1):
        file(lib, FORMATION, mean=0.52, std=0.3, restarts=2, hp={"lr": 1e-3})
    assert sources()[0] == "intensify"
    file(lib, FORMATION, mean=0.52, std=0.3, restarts=2, hp={"lr": 1e-3})
    # A hair above with a wide spread, over INTENSIFY_UP_TO restarts: it never clears, and stops.
    assert case_of(lib, incumbent).best_result_id == incumbent.id
    assert "intensify" not in sources()


def test_a_quarantined_case_is_never_selected_and_the_trail_is_kept(lib, client) -> None:
    bad = case_of(lib, file(lib, FORMATION, mean=0.9))
    body = {"preset": "formation-5"}
    assert (
        client.post("/v1/recommendations", json=body).json()["neighbours"][0]["case_id"] == bad.id
    )
    assert client.post(f"/v1/cases/{bad.id}/quarantine", json={}).status_code == 422
    # Found by make fuzz as the admin: PostgreSQL's text cannot hold NUL, which was a 500.
    nul = client.post(f"/v1/cases/{bad.id}/quarantine", json={"reason": "a\u0000b"})
    assert nul.status_code == 422 and nul.json()["message"].startswith("reason:"), nul.text
    resp = client.post(
        f"/v1/cases/{bad.id}/quarantine", json={"reason": "trained on a broken simulator"}
    )
    assert resp.status_code == 200 and resp.json()["status"] == "quarantined"
    assert (
        client.post(f"/v1/cases/{bad.id}/quarantine", json={"reason": "again"}).status_code == 409
    )
    sel = client.post("/v1/recommendations", json=body).json()
    assert sel["source"] == "default" and bad.id not in [n["case_id"] for n in sel["neighbours"]]
    with pytest.raises(Exception) as refused:
        self_learning.sample_cases(lib, self_learning.make_plan(CycleIn(case_ids=[bad.id])))
    assert "quarantined" in str(refused.value.errors())
    assert (
        client.post(f"/v1/cases/{bad.id}/restore", json={"reason": "simulator fixed"}).status_code
        == 200
    )
    assert (
        client.post("/v1/recommendations", json=body).json()["neighbours"][0]["case_id"] == bad.id
    )
    trail = client.get(f"/v1/cases/{bad.id}/events").json()["items"]
    assert [(e["action"], e["actor"], e["reason"]) for e in trail] == [
        ("quarantine", "local", "trained on a broken simulator"),
        ("restore", "local", "simulator fixed"),
    ]


def test_export_then_import_round_trips(lib, tmp_path) -> None:
    first = file(lib, FORMATION, mean=0.7)
    file(lib, FORMATION, mean=0.95, std=0.01, hp={"lr": 2e-3})
    quarantined = case_of(lib, file(lib, CONTAINMENT, mean=0.4))
    curation.set_status(lib, quarantined, status="quarantined", actor="alice", reason="suspect")
    original = list(exchange.export_lines(lib))
    (tmp_path / "lib.jsonl").write_text("\n".join(original) + "\n")
    name = f"cogrl_import_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    try:
        from app.migrate import migrate_database

        migrate_database(url)
        runner = CliRunner()
        out = runner.invoke(
            cli, ["library", "import", str(tmp_path / "lib.jsonl"), "--database-url", url]
        )
        assert out.exit_code == 0, out.output
        again = runner.invoke(
            cli, ["library", "import", str(tmp_path / "lib.jsonl"), "--database-url", url]
        )
        assert "0 case(s)" in again.output and "2 already had a case here" in again.output
        exported = runner.invoke(
            cli, ["library", "export", str(tmp_path / "back.jsonl"), "--database-url", url]
        )
        assert exported.exit_code == 0, exported.output
        back = (tmp_path / "back.jsonl").read_text().splitlines()
    finally:
        from app.db import engine_for

        engine_for(url).dispose()
        drop_database(name)

    def comparable(line: str) -> dict[str, Any]:
        rec = json.loads(line)
        case = {
            k: v
            for k, v in rec["case"].items()
            if k not in ("id", "best_result_id", "origin", "revisited_at")
        }
        results = [
            {k: v for k, v in r.items() if k not in ("id", "job_id", "provenance")}
            for r in rec["results"]
        ]
        best = [r["outcome"] for r in rec["results"] if r["id"] == rec["case"]["best_result_id"]]
        return {
            "spec": rec["spec"],
            "case": case,
            "results": results,
            "best": best,
            "events": [
                (e["action"], e["actor"], e["reason"])
                for e in rec["events"]
                if e["action"] != "import"
            ],
        }

    assert sorted(map(json.dumps, map(comparable, back[1:]))) == sorted(
        map(json.dumps, map(comparable, original[1:]))
    )
    imported = [json.loads(line) for line in back[1:]]
    assert {c["case"]["origin"] for c in imported} == {"imported"}
    formation = next(c for c in imported if c["spec"]["kind"] == "formation")
    assert formation["results"][0]["provenance"]["imported_from"]["result_id"] == first.id
    assert [e["action"] for e in formation["events"]] == ["import"]


def test_the_lock_keeps_a_second_cycle_out(lib, client) -> None:
    weak = case_of(lib, file(lib, FORMATION, mean=0.2, restarts=1))
    strong = case_of(lib, file(lib, CONTAINMENT, mean=0.9))
    plan = self_learning.make_plan(
        CycleIn(budget={"env_steps": 100_000}, restarts=2, cases=2, candidates_per_case=2)
    )
    cycle, run_ids = self_learning.start_cycle(lib, plan=plan, trigger="api", actor="test")
    assert cycle.status == "running" and [s["case_id"] for s in cycle.sampled] == [
        weak.id,
        strong.id,
    ]
    sources = [c.source for c in cycle.candidates if c.case_id == weak.id]
    assert sources[0] == "retest" and len(run_ids) == 2 * len(cycle.candidates)
    jobs_ = lib.scalars(select(Job).where(Job.id.in_([c.job_id for c in cycle.candidates]))).all()
    assert {j.purpose for j in jobs_} == {"self_learning"}
    assert all(j.selection["proposal"]["cycle_id"] == cycle.id for j in jobs_)
    # The same transaction sees the running cycle; another connection is kept out by the advisory lock.
    with pytest.raises(self_learning.CycleBusy, match="is running"):
        self_learning.start_cycle(lib, plan=plan, trigger="beat", actor="beat")
    with session_factory()() as other:
        with pytest.raises(self_learning.CycleBusy, match="another process"):
            self_learning.start_cycle(other, plan=plan, trigger="beat", actor="beat")
        other.rollback()
    resp = client.post("/v1/self-learning/runs", json={"restarts": 2})
    assert resp.status_code == 409 and cycle.id in resp.json()["detail"]
    # And the database itself refuses a second running row, whatever the caller.
    with pytest.raises(IntegrityError):
        with lib.begin_nested():
            lib.add(
                Cycle(
                    status="running",
                    trigger="api",
                    actor="x",
                    plan={},
                    budget_env_steps=1,
                    spent_env_steps=0,
                    sampled=[],
                    kept=[],
                    summary={},
                )
            )
            lib.flush()
    assert lib.scalar(select(func.count()).select_from(Cycle).where(Cycle.status == "running")) == 1
    # Cancelling frees the slot: its open jobs are cancelled and the next cycle may start.
    self_learning.cancel_cycle(lib, cycle, "test")
    assert cycle.status == "cancelled" and cycle.summary["jobs"] == {
        "cancelled": len(cycle.candidates)
    }
    nxt, _ = self_learning.start_cycle(lib, plan=plan, trigger="beat", actor="beat")
    assert nxt.status == "running" and nxt.id != cycle.id


def test_cycle_plan_refusals_name_the_field(client) -> None:
    for body, words in [
        ({"restarts": 1000}, "restarts"),
        ({"fixed_hyperparameters": {"warp": 1}}, "fixed_hyperparameters.warp"),
        ({"fixed_hyperparameters": {"lr": -1}}, "fixed_hyperparameters.lr"),
        ({"cases": 0}, "cases"),
    ]:
        resp = client.post("/v1/self-learning/runs", json=body)
        assert resp.status_code == 422 and words in resp.json()["message"], (body, resp.text)


def test_beat_starts_cycles_only_when_asked() -> None:
    from app.queue import SELF_LEARNING_START, make_celery
    from app.settings import Settings

    assert Settings(profile="test").self_learning_interval_s == 0
    assert "self-learning" not in make_celery(Settings(profile="test")).conf.beat_schedule
    entry = make_celery(Settings(profile="test", self_learning_interval_s=90)).conf.beat_schedule[
        "self-learning"
    ]
    assert entry["task"] == SELF_LEARNING_START and entry["schedule"].total_seconds() == 90
    assert Settings(profile="development").self_learning_interval_s == 3600


def test_the_tree_and_the_full_pass_find_the_same_neighbours() -> None:
    import dataclasses

    import numpy as np

    from app.library import matcher

    rng = np.random.default_rng(3)
    n = matcher.TREE_FROM + 1000
    m = rng.normal(size=(n, len(FEATURES))) * rng.uniform(0.1, 5, size=len(FEATURES))
    snap = matcher.build("t", [f"c{i:05d}" for i in range(n)], ["crl_cbam"] * n, m)
    flat = dataclasses.replace(snap, tree=None)
    assert snap.tree is not None
    for row in rng.integers(0, n, size=40):
        q = dict(
            zip(
                FEATURES,
                np.clip(m[row] + rng.normal(scale=0.05, size=len(FEATURES)), snap.lo, snap.hi),
            )
        )
        exclude = {f"c{row:05d}"}
        fast = matcher.nearest(snap, q, 5, exclude=exclude)
        full = matcher.nearest(flat, q, 5, exclude=exclude)
        assert [x.case_id for x in fast] == [x.case_id for x in full]
        assert [x.distance for x in fast] == pytest.approx([x.distance for x in full])


def test_importance_ranks_what_changed_the_score_within_cases(lib, client) -> None:
    """Two cases of different difficulty, where lr moves the score and batch_size does not: PED-ANOVA
    over scores relative to each case's mean puts lr first; the API and the Algorithms page show it."""
    from app.library import importance

    assert importance.importances(lib, "crl_cbam")["importances"] is None  # empty library
    for spec, base in ((FORMATION, 0.6), (CONTAINMENT, 0.2)):
        for i, lr in enumerate([1e-4, 3e-4, 1e-3, 3e-3, 5e-3, 8e-3]):
            file(
                lib,
                spec,
                mean=base + 0.3 * (lr > 2e-3) + 0.01 * (i % 2),
                hp={"lr": lr, "batch_size": [16, 32, 64][i % 3]},
            )
    got = importance.importances(lib, "crl_cbam")
    assert got["results"] == 12 and got["cases"] == 2
    ranked = list(got["importances"])
    assert ranked[0] == "lr" and got["importances"]["lr"] > 0.5
    assert set(ranked) == {"lr", "batch_size"}  # nothing else varied
    resp = client.get("/v1/algorithms/crl_cbam/importance")
    assert resp.status_code == 200 and list(resp.json()["importances"])[0] == "lr"
    assert client.get("/v1/algorithms/nope/importance").status_code == 404
    assert importance.importances(lib, "maddpg")["importances"] is None
    html = client.get("/algorithms").text
    assert 'id="importance-crl_cbam"' in html and "What mattered" in html

    # tpe_top narrows TPE to what mattered: its proposals move lr only; the rest is the incumbent's.
    from app.library import proposals

    case = lib.scalar(select(Case).where(Case.spec_id == specs.store(lib, FORMATION).id))
    got = proposals.propose(lib, case, count=12, budget_env_steps=1000, fixed={}, seed=3, tpe_top=1)
    tpe = [p for p in got if p.source == "tpe"]
    assert tpe and all("most important hyperparameters (lr)" in p.why for p in tpe)
    for p in tpe:
        moved = {k for k, v in p.hyperparameters.items() if case.hyperparameters.get(k) != v}
        assert moved <= {"lr"}, moved
    wide = proposals.propose(lib, case, count=12, budget_env_steps=1000, fixed={}, seed=3)
    assert any(
        {k for k, v in p.hyperparameters.items() if case.hyperparameters.get(k) != v} - {"lr"}
        for p in wide
        if p.source == "tpe"
    )


def test_a_cases_extra_team_that_does_not_fit_a_new_scenario_is_dropped_and_said() -> None:
    """A user's unfit extra team is a 422 (tests/test_api_validation.py); one that came with a
    case's choice is set to none, and the reason says so."""
    from app.library.control import _fit_extra_team
    from app.library.schemas import Selection
    from sim import preset

    def chosen(n: int) -> Selection:
        return Selection(
            algorithm="crl_cbam",
            hyperparameters={"extra_team": n},
            source="case",
            reason="best lower bound",
            confidence=1.0,
            feature_version=1,
            features={},
        )

    spec = preset("containment-8")  # 2 landmarks
    unfit, fit = chosen(9), chosen(12)
    _fit_extra_team(spec, unfit, None)
    _fit_extra_team(spec, fit, None)
    assert unfit.hyperparameters["extra_team"] == 0 and "extra team of 9" in unfit.reason
    assert fit.hyperparameters["extra_team"] == 12 and fit.reason == "best lower bound"
