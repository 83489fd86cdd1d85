"""Self-learning under the stop rule, on real PostgreSQL in a rolled-back transaction: candidates
get a target and a cap, TPE candidates are pruned by Optuna's successive halving against the
case's other TPE runs, and a cycle counts the env steps its runs trained."""

from __future__ import annotations

from contextlib import contextmanager, nullcontext
from typing import Any

import pytest
from optuna.trial import TrialState
from sqlalchemy import select
from sqlalchemy.exc import OperationalError

from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.library.budgets import DEFAULT_TARGET
from app.library.proposals import Proposal
from app.library.scoring import Score
from app.library.service import file_result
from app.models import Case, CaseResult, Cycle, Job, Run, RunStatus
from app.scenarios import service as specs
from app.self_learning import pruning
from app.self_learning import service as self_learning
from app.self_learning.schemas import CycleIn
from learn import registry
from learn.common import StopRule
from learn.training import train
from sim.spec import ScenarioSpec
from tests.conftest import TINY_HP, user_selection

SMALL = ScenarioSpec(kind="formation", n_agents=3, n_landmarks=1, map_size=2.0, n_obstacles=0)
OTHER = ScenarioSpec(kind="formation", n_agents=4, n_landmarks=1, map_size=2.5, n_obstacles=0)
SUMMARY = {"mean_steps": 40.0, "mean_reward": -1.0, "collisions": 0.0, "final_distance": 0.2}


def case_with(db: Any, spec: ScenarioSpec, success: float, budget: int = 1000) -> Case:
    """A case whose incumbent has this mean validation success (percent)."""
    hp = registry.parse("crl_cbam", TINY_HP).model_dump()
    job = jobs.insert_job(
        db,
        spec_row=specs.store(db, spec),
        selection=user_selection(spec, hp),
        budget_env_steps=budget,
        restarts=1,
        seed=0,
        eval_episodes=3,
        purpose="online",
    )
    filed = file_result(db, job, Score(success / 100, 0.02, 1), {"success_rate": {"mean": success}})
    case = db.get(Case, filed.case_id)
    db.refresh(case)
    return case


def tpe_cycle(
    db: Any, monkeypatch: pytest.MonkeyPatch, case: Case, n: int, env_steps: int, restarts: int
) -> tuple[Cycle, list[Job]]:
    """A cycle on `case` whose candidates are `n` TPE proposals (the proposer is replaced: which
    sources a real case gets first depends on its history)."""
    proposals = [
        Proposal(
            "tpe",
            "crl_cbam",
            registry.parse("crl_cbam", {**TINY_HP, "lr": 1e-4 * (i + 1)}).model_dump(),
            f"test proposal {i}",
        )
        for i in range(n)
    ]
    monkeypatch.setattr(self_learning, "propose", lambda *a, **k: proposals)
    plan = self_learning.make_plan(
        CycleIn(
            budget={"env_steps": n * env_steps * restarts},
            candidate_env_steps=env_steps,
            restarts=restarts,
            case_ids=[case.id],
            candidates_per_case=n,
            eval_episodes=3,
        )
    )
    cycle, _ = self_learning.start_cycle(db, plan=plan, trigger="api", actor="test")
    ids = [c.job_id for c in cycle.candidates]
    found = {j.id: j for j in db.scalars(select(Job).where(Job.id.in_(ids)))}
    return cycle, [found[i] for i in ids]


def curve(values: list[float], every: int) -> list[dict[str, float]]:
    return [
        {"env_steps": every * (i + 1), "success_rate": v, **SUMMARY} for i, v in enumerate(values)
    ]


def finish(db: Any, run: Run, points: list[dict[str, float]], reason: str) -> None:
    """A run closed as the worker closes one: its stop in its progress, its curve, the env steps
    it trained and its final metrics."""
    run.status, run.worker = RunStatus.RUNNING, "test"
    run.progress = {"stop": {"reason": reason, "env_steps": int(points[-1]["env_steps"])}}
    db.flush()
    metrics = {k: v for k, v in points[-1].items() if k not in ("env_steps", "updates", "wall_s")}
    job_runs.finish_run(
        db,
        run,
        RunStatus.SUCCEEDED,
        metrics=metrics,
        curve=points,
        env_steps=int(points[-1]["env_steps"]),
        worker="test",
    )


def opener(db: Any) -> pruning.Opener:
    return lambda: nullcontext(db)


def strong_history(db: Any, monkeypatch: pytest.MonkeyPatch, case: Case, cap: int) -> Cycle:
    """An earlier, closed cycle of three TPE candidates of `cap` env steps that climbed to 100 %,
    curve points at every tenth of the cap (one stopped on its target, one ran to its cap, one
    was pruned: its curve ends there)."""
    cycle, done = tpe_cycle(db, monkeypatch, case, 3, cap, 1)
    every = cap // 10
    finish(db, done[0].runs[0], curve([20, 50, 80, 100, 100], every), "target_met")
    finish(db, done[1].runs[0], curve([30, 60, 70, 90] + [100] * 6, every), "budget_spent")
    finish(db, done[2].runs[0], curve([20, 40, 60, 60], every), pruning.PRUNED)
    assert self_learning.advance(db, cycle.id) == [cycle.id]
    return cycle


def test_successive_halving_prunes_a_clearly_worse_curve_and_keeps_a_better_one(
    lib: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    case = case_with(lib, SMALL, 60.0)
    strong_history(lib, monkeypatch, case, 2000)
    # This cycle: the run being judged and a sibling TPE candidate still queued (no evidence).
    _, (mine, queued) = tpe_cycle(lib, monkeypatch, case, 2, 2000, 2)
    judge = pruning.judge_for(mine, opener(lib))
    assert judge is not None

    others = pruning.finished_trials(lib, case.id, mine.id)
    assert [t.pruned for t in others] == [False, False, True]
    study, _, running = pruning.study_of(others, curve([0, 0], 200), mine.budget_env_steps)
    assert study.direction.name == "MAXIMIZE"
    assert [t.state for t in study.trials] == [
        TrialState.COMPLETE,
        TrialState.COMPLETE,
        TrialState.PRUNED,
        TrialState.RUNNING,
    ]
    assert running.intermediate_values == {200: 0.0, 400: 0.0}

    # The first rung is at a fifth of the 2,000-step cap: nothing is pruned before it, a curve
    # far below the others' there is, one above them is not, and the verdict is the same when
    # asked again (a resumed run replays it).
    worse, better = [0, 0, 10, 10], [40, 70, 80, 100]
    assert judge(curve(worse[:1], 200)) is None
    assert judge(curve(worse[:2], 200)) == pruning.PRUNED
    assert judge(curve(worse[:2], 200)) == pruning.PRUNED
    for n in range(1, 5):
        assert judge(curve(better[:n], 200)) is None
    # Between rungs there is nothing to decide; at the next rung (800 steps) a run that stays
    # below the others is pruned there.
    assert judge(curve([50, 50, 10], 200)) is None
    assert judge(curve([50, 50, 10, 10], 200)) == pruning.PRUNED

    # The run's own job's restarts are not its competitors; other sources get no judge.
    finish(lib, mine.runs[1], curve([100, 100, 100, 100], 200), "target_met")
    assert len(pruning.finished_trials(lib, case.id, mine.id)) == 3
    assert len(pruning.finished_trials(lib, case.id, queued.id)) == 4
    online = lib.scalar(select(Job).where(Job.purpose == "online"))
    assert pruning.judge_for(online, opener(lib)) is None
    retest = Job(purpose="self_learning", selection={"proposal": {"source": "retest"}})
    assert pruning.judge_for(retest, opener(lib)) is None


def test_fewer_than_three_other_runs_prune_nothing(
    lib: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    case = case_with(lib, SMALL, 60.0)
    cycle, done = tpe_cycle(lib, monkeypatch, case, 3, 2000, 1)
    for job in done[:2]:
        finish(lib, job.runs[0], curve([100] * 10, 200), "target_met")
    judge = pruning.judge_for(done[2], opener(lib))
    assert judge is not None and judge(curve([0, 0], 200)) is None


def test_a_database_error_in_the_judge_lets_the_run_go_on(
    lib: Any, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    case = case_with(lib, SMALL, 60.0)
    _, (job,) = tpe_cycle(lib, monkeypatch, case, 1, 2000, 1)

    @contextmanager
    def gone():  # type: ignore[no-untyped-def]
        raise OperationalError("SELECT 1", {}, Exception("server closed the connection"))
        yield

    judge = pruning.judge_for(job, gone)
    assert judge is not None and judge(curve([0, 0], 200)) is None
    assert "pruning of job" in caplog.text and "OperationalError" in caplog.text


def test_candidates_aim_at_what_they_must_beat_within_their_env_steps(lib: Any) -> None:
    strong = case_with(lib, SMALL, 97.5, budget=1000)
    weak = case_with(lib, OTHER, 40.0, budget=1000)
    for given in (3000, None):
        plan = self_learning.make_plan(
            CycleIn(
                budget={"env_steps": 100_000},
                candidate_env_steps=given,
                restarts=2,
                case_ids=[strong.id, weak.id],
                candidates_per_case=2,
                fixed_hyperparameters=TINY_HP,
            )
        )
        cycle, _ = self_learning.start_cycle(lib, plan=plan, trigger="api", actor="test")
        assert len(cycle.candidates) == 4
        for cand in cycle.candidates:
            job = lib.get(Job, cand.job_id)
            case = strong if cand.case_id == strong.id else weak
            mean = case.metrics["success_rate"]["mean"]
            target = job.target["success_rate"]
            assert target >= DEFAULT_TARGET and target >= mean
            assert target == (97.5 if case is strong else DEFAULT_TARGET)
            steps = given or 1000  # the incumbent's budget
            assert job.budget_env_steps == job.schedule_env_steps == steps
            assert job.selection["target"]["source"] == "default"
            assert job.selection["budget"]["cap"] == job.selection["budget"]["env_steps"] == steps
            assert set(job.selection["why"]) >= {"target", "budget"}
        self_learning.cancel_cycle(lib, cycle, "test")

    assert self_learning.candidate_target(Case(metrics={"success_rate": {"mean": 100.0}})) == 100
    assert self_learning.candidate_target(Case(metrics={})) == DEFAULT_TARGET


def test_a_cycle_counts_the_env_steps_its_pruned_runs_trained(
    lib: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Real training of a TPE candidate under the rule the worker builds: pruned against three
    strong earlier runs at its first rung, each restart trains a fraction of its cap, and the
    cycle's spent env steps are what they trained."""
    case = case_with(lib, SMALL, 60.0)
    cap = 400
    strong_history(lib, monkeypatch, case, cap)
    cycle, (job,) = tpe_cycle(lib, monkeypatch, case, 1, cap, 2)
    assert cycle.summary["planned_env_steps"] == 2 * cap
    trained = []
    for run in sorted(job.runs, key=lambda r: r.restart):
        # As worker/runner.py builds it.
        stop = StopRule(
            **(job.target or {}),
            cap=job.budget_env_steps,
            judge=pruning.judge_for(job, opener(lib)),
        )
        outcome = train(
            specs.load(job.spec),
            job.algorithm,
            dict(job.hyperparameters),
            job.schedule_env_steps or job.budget_env_steps,
            run.seed,
            stop=stop,
        )
        assert outcome.stop["reason"] == pruning.PRUNED, outcome.stop
        assert pruning.first_rung(cap) <= outcome.env_steps < cap
        finish(lib, run, outcome.curve, outcome.stop["reason"])
        assert run.env_steps == outcome.env_steps
        trained.append(outcome.env_steps)
    assert self_learning.advance(lib, cycle.id) == [cycle.id]
    lib.refresh(cycle)
    assert cycle.spent_env_steps == sum(trained) < cycle.summary["planned_env_steps"]
    result = lib.scalar(select(CaseResult).where(CaseResult.job_id == job.id))
    assert result is not None
    done = lib.get(Job, job.id)
    lib.refresh(done)
    assert [r["stop"]["reason"] for r in done.result["restarts"]] == [pruning.PRUNED] * 2
