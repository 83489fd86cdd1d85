"""The state machine on PostgreSQL: one effect per job however often its message arrives."""

from __future__ import annotations

from sqlalchemy import func, select

from app.db import session_factory
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.models import CaseResult, Job, PolicyRecord, Run
from tests.conftest import TINY_HP
from worker.runner import run_training


def _job(restarts: int = 1) -> str:
    body = JobIn(
        preset="formation-5",
        hyperparameters=TINY_HP,
        budget={"env_steps": 300},
        restarts=restarts,
        eval_episodes=3,
        seed=42,
    )
    with session_factory()() as s, s.begin():
        job = jobs.create_job(s, body.submission())
        return job.id


def test_second_delivery_of_a_finished_run_does_nothing(database) -> None:
    job_id = _job()
    with session_factory()() as s:
        run_id = s.scalar(select(Run.id).where(Run.job_id == job_id))
    assert run_training(run_id) == "succeeded"
    assert run_training(run_id) == "skipped"
    with session_factory()() as s:
        job = s.get(Job, job_id)
        assert job.status == "succeeded"
        assert (
            s.scalar(
                select(func.count()).select_from(PolicyRecord).where(PolicyRecord.job_id == job_id)
            )
            == 1
        )
        assert (
            s.scalar(
                select(func.count()).select_from(CaseResult).where(CaseResult.job_id == job_id)
            )
            == 1
        )
        assert s.get(Run, run_id).attempts == 1


def test_finalize_waits_for_every_restart_and_runs_once(database) -> None:
    job_id = _job(restarts=2)
    with session_factory()() as s:
        first, second = s.scalars(
            select(Run.id).where(Run.job_id == job_id).order_by(Run.restart)
        ).all()
    run_training(first)
    with session_factory()() as s:
        assert s.get(Job, job_id).status == "running"
    run_training(second)
    with session_factory()() as s, s.begin():
        job = s.get(Job, job_id)
        assert job.status == "succeeded" and len(job.result["restarts"]) == 2
        before = dict(job.result)
        job_runs.finalize_job(s, job_id)  # again: no change
        assert s.get(Job, job_id).result == before


def test_cancel_of_a_queued_job_is_immediate(db) -> None:
    body = JobIn(preset="containment-8", budget={"env_steps": 1000}, restarts=3)
    job = jobs.create_job(db, body.submission())
    jobs.cancel_job(db, job)
    db.refresh(job)
    assert job.status == "cancelled"
    assert {r.status for r in job.runs} == {"cancelled"}
    assert job_runs.claim_run(db, job.runs[0].id, "w") is None


def test_spec_is_stored_once(db) -> None:
    a = jobs.create_job(db, JobIn(preset="formation-15", budget={"env_steps": 1000}).submission())
    b = jobs.create_job(
        db,
        JobIn(
            task={"kind": "formation", "n_agents": 15},
            environment={"map_size": 3},
            budget={"env_steps": 1000},
        ).submission(),
    )
    assert a.spec_id == b.spec_id
