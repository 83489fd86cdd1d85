"""Liveness by one clock: heartbeats are stamped and judged by the database's clock (PostgreSQL and
SQLite alike), whatever the host's clock says; the reaper judges silence only over time it watched;
a worker whose run was taken over writes nothing more. The worker processes themselves, skewed,
stopped and cut off from the database, are in tests/test_chaos_liveness.py."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest
from sqlalchemy import select, update
from sqlalchemy.orm import Session

from app.db import db_ago, db_now, engine_for, session_factory
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.migrate import migrate_database
from app.models import Artifact, Run, RunStatus
from app.settings import get_settings
from worker.runner import RunCheckpoint
from worker.tasks import Watch, reap_once

ELSEWHERE = "another-host:1:feed"  # a holder on another host: only its heartbeat says it lives


@pytest.fixture(params=["postgresql", "sqlite"])
def session(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Session]:
    """The test's PostgreSQL transaction, or a migrated SQLite file (the embedded default)."""
    if request.param == "postgresql":
        yield request.getfixturevalue("db")
        return
    url = f"sqlite:///{tmp_path / 'liveness.sqlite3'}"
    migrate_database(url)
    with Session(engine_for(url), expire_on_commit=False) as s:
        yield s
    engine_for(url).dispose()


def claimed_run(session: Session, worker: str = ELSEWHERE) -> Run:
    job = jobs.create_job(
        session, JobIn(preset="formation-5", budget={"env_steps": 1000}).submission()
    )
    run = job_runs.claim_run(session, job.runs[0].id, worker)
    assert run is not None
    return run


def skew_host_clock(monkeypatch: pytest.MonkeyPatch, by_s: float) -> None:
    """The application host's clock, off by `by_s`: what a skewed worker or reaper would read."""
    off = timedelta(seconds=by_s)
    monkeypatch.setattr(job_runs, "utcnow", lambda: datetime.now(UTC) + off)


def database_now(session: Session) -> datetime:
    now = session.scalar(select(db_now()))
    assert now is not None
    return now


def beat_at(session: Session, run: Run, seconds_ago: float) -> None:
    session.execute(update(Run).where(Run.id == run.id).values(heartbeat_at=db_ago(seconds_ago)))


@pytest.mark.parametrize("skew_s", [-70.0, 70.0])
def test_beats_are_stamped_and_judged_by_the_database_clock(
    session: Session, monkeypatch: pytest.MonkeyPatch, skew_s: float
) -> None:
    skew_host_clock(monkeypatch, skew_s)
    run = claimed_run(session)
    assert job_runs.heartbeat(session, run.id, ELSEWHERE)
    session.refresh(run)
    assert run.heartbeat_at is not None
    assert abs((database_now(session) - run.heartbeat_at).total_seconds()) < 5
    assert run.id not in {r.id for r in job_runs.stale_runs(session)}
    assert not job_runs.holder_is_gone(session, run)
    assert job_runs.claim_run(session, run.id, "me:2:beef") is None  # a live holder keeps it

    timeout = get_settings().heartbeat_timeout_s
    beat_at(session, run, timeout - 5)
    assert run.id not in {r.id for r in job_runs.stale_runs(session)}
    beat_at(session, run, timeout + 1)
    assert run.id in {r.id for r in job_runs.stale_runs(session)}
    assert job_runs.holder_is_gone(session, run)
    taken = job_runs.claim_run(session, run.id, "me:2:beef")
    assert taken is not None and taken.worker == "me:2:beef" and taken.attempts == 2


def test_progress_beats_too_by_the_database_clock(
    session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    skew_host_clock(monkeypatch, -70.0)
    run = claimed_run(session)
    beat_at(session, run, get_settings().heartbeat_timeout_s + 1)
    job_runs.record_progress(session, run.id, ELSEWHERE, 10, 1, {"fraction": 0.01})
    assert run.id not in {r.id for r in job_runs.stale_runs(session)}


def test_a_holder_that_beats_after_it_was_judged_gone_keeps_its_run(
    session: Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A stopped worker resumes between the claim's judgement and its UPDATE: the claim loses."""
    run = claimed_run(session)
    beat_at(session, run, get_settings().heartbeat_timeout_s + 1)
    judge = job_runs.holder_is_gone

    def judged_then_beats(s: Session, r: Run) -> bool:
        gone = judge(s, r)
        assert gone and job_runs.heartbeat(s, r.id, ELSEWHERE)
        return gone

    monkeypatch.setattr(job_runs, "holder_is_gone", judged_then_beats)
    assert job_runs.claim_run(session, run.id, "me:2:beef") is None
    session.refresh(run)
    assert run.worker == ELSEWHERE and run.attempts == 1


def test_the_reaper_judges_silence_only_over_time_it_watched() -> None:
    timeout, every = 6.0, 1.0
    t0 = datetime(2026, 12, 24, tzinfo=UTC)
    w = Watch()
    assert w.contact(t0, timeout, every) == 0  # a new process has watched nothing yet
    for s in range(1, 8):
        watched = w.contact(t0 + timedelta(seconds=s), timeout, every)
    assert watched == 7
    w.lost()  # a tick could not reach the database
    back = t0 + timedelta(seconds=100)
    assert w.contact(back, timeout, every) == 0
    assert w.contact(back + timedelta(seconds=5), timeout, every) == 5
    # Silent itself for longer than a heartbeat timeout (stopped, or the host asleep): again 0.
    assert w.contact(back + timedelta(seconds=12), timeout, every) == 0


def test_the_reaper_requeues_silent_runs_only_when_it_watched(session: Session) -> None:
    run = claimed_run(session)
    beat_at(session, run, get_settings().heartbeat_timeout_s + 1)
    assert reap_once(session, judge_silence=False)["requeued"] == 0
    session.refresh(run)
    assert run.status == RunStatus.RUNNING
    assert reap_once(session, judge_silence=True)["requeued"] == 1
    session.refresh(run)
    assert run.status == RunStatus.QUEUED and run.error == "worker stopped reporting"


def test_a_superseded_worker_writes_no_checkpoint_and_no_progress(database: str) -> None:
    """Worker A was presumed dead and B took the run over: A's late writes change nothing."""
    with session_factory()() as s, s.begin():
        run = claimed_run(s, "host-a:1:aaaa")
        run_id, job_id = run.id, run.job_id
    RunCheckpoint(run_id, job_id, "host-a:1:aaaa").save(b"a's checkpoint")
    with session_factory()() as s, s.begin():
        beat_at(s, s.get(Run, run_id), get_settings().heartbeat_timeout_s + 1)
    with session_factory()() as s, s.begin():
        assert job_runs.claim_run(s, run_id, "host-b:2:bbbb") is not None
    b = RunCheckpoint(run_id, job_id, "host-b:2:bbbb")
    b.save(b"b's checkpoint")
    RunCheckpoint(run_id, job_id, "host-a:1:aaaa").save(b"a's late checkpoint")
    assert b.load() == b"b's checkpoint"
    with session_factory()() as s, s.begin():
        job_runs.record_progress(s, run_id, "host-a:1:aaaa", 999, 9, {"fraction": 0.9})
        assert not job_runs.heartbeat(s, run_id, "host-a:1:aaaa")
        run = s.get(Run, run_id)
        job_runs.finish_run(s, run, RunStatus.SUCCEEDED, metrics={"x": 1}, worker="host-a:1:aaaa")
    with session_factory()() as s:
        run = s.get(Run, run_id)
        assert (run.status, run.worker, run.env_steps) == ("running", "host-b:2:bbbb", 0)
        kinds = s.scalars(select(Artifact.kind).where(Artifact.run_id == run_id)).all()
        assert kinds == ["checkpoint"]
