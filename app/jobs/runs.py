"""A job's runs: the state machine the database owns.

Every transition is a conditional UPDATE (`... WHERE status = 'queued'`), so a message delivered
twice, or two workers racing for one run, has one effect. Workers claim runs, report progress and
finish them; the last run to finish finalises the job; the reaper finds the runs whose holder is
gone.
"""

from __future__ import annotations

import os
import secrets
import socket
from datetime import timedelta
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from app import queue
from app.artifacts.service import ArtifactKind, delete_artifacts, save_artifact
from app.db import db_ago, db_now, rows_changed, utcnow
from app.library.configuration import Configuration
from app.library.scoring import aggregate, score
from app.library.service import file_result
from app.models import TERMINAL, Artifact, Job, JobStatus, PolicyRecord, Run, RunMetric, RunStatus
from app.policies.service import born_published
from app.settings import get_settings

_NONCE = secrets.token_hex(4)


def worker_name() -> str:
    """This process: host, pid and a nonce (a reused pid is another worker)."""
    return f"{socket.gethostname()}:{os.getpid()}:{_NONCE}"


def holder_is_gone(session: Session, run: Run) -> bool:
    """True when the worker that holds a running run is known to be dead: its heartbeat is stale
    by the database's clock (judged in SQL, so no host's clock enters), or it ran on this host and
    its process no longer exists (a killed pool child's redelivered message then resumes at once
    instead of waiting out the heartbeat timeout)."""
    timeout = get_settings().heartbeat_timeout_s
    stale = session.scalar(
        select(Run.heartbeat_at.is_(None) | (Run.heartbeat_at < db_ago(timeout))).where(
            Run.id == run.id
        )
    )
    if stale:
        return True
    host, _, rest = (run.worker or "").partition(":")
    pid = rest.partition(":")[0]
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def claim_run(session: Session, run_id: str, worker: str) -> Run | None:
    """Take a queued run, or a running one whose worker is gone; None if it is not ours to run.

    The UPDATE is conditional on the state just read (status and attempts), so of two workers
    racing for one run exactly one wins. A run that has used up COGRL_MAX_ATTEMPTS is failed here
    instead of started again: a job that kills its worker every time cannot loop forever.
    """
    settings = get_settings()
    now = db_now()
    run = session.get(Run, run_id, populate_existing=True)
    if run is None or run.status in TERMINAL:
        return None
    if run.status == RunStatus.RUNNING and not holder_is_gone(session, run):
        return None  # a live worker has it (a duplicate delivery)
    # On the state just read, its heartbeat included: a holder that beat since it was judged gone
    # (a stopped worker that resumed) keeps its run.
    seen = (
        (Run.id == run_id)
        & (Run.status == run.status)
        & (Run.attempts == run.attempts)
        & Run.heartbeat_at.is_not_distinct_from(run.heartbeat_at)
    )
    if run.attempts >= settings.max_attempts:
        reason = (
            f"gave up after {run.attempts} attempt(s); last: {run.error or 'the worker was lost'}"
        )
        if rows_changed(
            session.execute(
                update(Run)
                .where(seen)
                .values(status=RunStatus.FAILED, finished_at=now, error=reason)
                .execution_options(synchronize_session=False)
            )
        ):
            finalize_job(session, run.job_id)
        return None
    claimed = rows_changed(
        session.execute(
            update(Run)
            .where(seen)
            .values(
                status=RunStatus.RUNNING,
                attempts=Run.attempts + 1,
                heartbeat_at=now,
                worker=worker,
                started_at=func.coalesce(Run.started_at, now),
            )
            .execution_options(synchronize_session=False)
        )
    )
    if not claimed:
        return None
    run = session.get(Run, run_id, populate_existing=True)
    assert run is not None
    session.execute(
        update(Job)
        .where(Job.id == run.job_id, Job.status == JobStatus.QUEUED)
        .values(status=JobStatus.RUNNING, started_at=now)
    )
    return run


def heartbeat(session: Session, run_id: str, worker: str) -> bool:
    """Beat the heart of a run we hold; False when it is no longer ours (taken over, or closed)."""
    return bool(
        rows_changed(
            session.execute(
                update(Run)
                .where(Run.id == run_id, Run.status == RunStatus.RUNNING, Run.worker == worker)
                .values(heartbeat_at=db_now())
                .execution_options(synchronize_session=False)
            )
        )
    )


def record_progress(
    session: Session,
    run_id: str,
    worker: str,
    env_steps: int,
    updates: int,
    progress: dict[str, Any],
    history: dict[str, Any] | None = None,
) -> bool:
    """Store progress and beat the heart, and with `history` (the report's training metrics)
    a row of the run's metric series; True when the job was asked to stop."""
    held = rows_changed(
        session.execute(
            update(Run)
            .where(Run.id == run_id, Run.status == RunStatus.RUNNING, Run.worker == worker)
            .values(env_steps=env_steps, updates=updates, progress=progress, heartbeat_at=db_now())
        )
    )
    if held and history is not None:  # a run taken over meanwhile records nothing of ours
        session.add(
            RunMetric(
                run_id=run_id,
                env_steps=env_steps,
                updates=updates,
                wall_s=float(progress.get("wall_s") or 0.0),
                values=history,
            )
        )
    job_id = select(Run.job_id).where(Run.id == run_id).scalar_subquery()
    return bool(session.scalar(select(Job.cancel_requested).where(Job.id == job_id)))


def finish_run(
    session: Session,
    run: Run,
    status: RunStatus,
    *,
    metrics: dict[str, Any] | None = None,
    curve: list[dict[str, Any]] | None = None,
    policy_blob: bytes | None = None,
    wall_s: float | None = None,
    error: str | None = None,
    env_steps: int | None = None,
    worker: str | None = None,
) -> None:
    """Close a run (only if it is still running, and still `worker`'s when one is named), then try
    to finalise its job."""
    q = update(Run).where(Run.id == run.id, Run.status == RunStatus.RUNNING)
    if worker is not None:
        q = q.where(Run.worker == worker)
    closed = rows_changed(
        session.execute(
            q.values(status=status, finished_at=utcnow(), error=error).execution_options(
                synchronize_session=False
            )
        )
    )
    if not closed:
        return
    session.refresh(run)
    if metrics is not None:
        run.metrics = metrics
    if curve is not None:
        run.curve = curve
    if wall_s is not None:
        run.wall_s = wall_s
    if env_steps is not None:
        run.env_steps = env_steps
    if policy_blob is not None:
        job = session.get(Job, run.job_id)
        assert job is not None
        # The service's own work is the shared library, unless it started from private weights.
        published = utcnow() if born_published(session, job) else None
        art = save_artifact(
            session,
            kind=ArtifactKind.POLICY,
            content=policy_blob,
            filename=f"policy-{run.id}.safetensors",
            media_type="application/octet-stream",
            job_id=job.id,
            run_id=run.id,
        )
        session.add(
            PolicyRecord(
                run_id=run.id,
                job_id=job.id,
                spec_id=job.spec_id,
                **Configuration.of(job).columns(),
                metrics=metrics or {},
                artifact_id=art.id,
                published_at=published,
                published_by="service" if published is not None else None,
            )
        )
    if status in (RunStatus.SUCCEEDED, RunStatus.CANCELLED) and run.checkpoint_id:
        ckpt = session.get(Artifact, run.checkpoint_id)
        run.checkpoint_id = None
        session.flush()
        if ckpt is not None:  # its object goes once this commits
            delete_artifacts(session, [ckpt])
    session.flush()
    finalize_job(session, run.job_id)


def requeue_run(
    session: Session, run: Run, error: str, *, worker: str | None = None, preempted: bool = False
) -> bool:
    """Give an attempt back to the queue while attempts remain; False when they are spent.

    A preempted attempt (its worker was shut down, SIGTERM) is handed back uncounted: deploys
    must not use up a job's attempts."""
    if not preempted and run.attempts >= get_settings().max_attempts:
        return False
    q = update(Run).where(Run.id == run.id, Run.status == RunStatus.RUNNING)
    if worker is not None:
        q = q.where(Run.worker == worker)
    values: dict[str, Any] = {"status": RunStatus.QUEUED, "error": error, "dispatched_at": None}
    if preempted:
        values["attempts"] = Run.attempts - 1
    return bool(
        rows_changed(
            session.execute(q.values(**values).execution_options(synchronize_session=False))
        )
    )


def finalize_job(session: Session, job_id: str) -> None:
    """When every run is over: aggregate, score, file the case, close the job. Runs once."""
    job = session.scalar(
        select(Job)
        .where(Job.id == job_id)
        .with_for_update(of=Job)
        .execution_options(populate_existing=True)
    )
    if job is None or job.status in TERMINAL:
        return
    runs = session.scalars(
        select(Run)
        .where(Run.job_id == job_id)
        .order_by(Run.restart)
        .execution_options(populate_existing=True)
    ).all()
    if any(r.status not in TERMINAL for r in runs):
        return
    now = utcnow()
    ok = [r for r in runs if r.status == RunStatus.SUCCEEDED and r.metrics]
    if job.cancel_requested and len(ok) < len(runs):
        job.status, job.finished_at = JobStatus.CANCELLED, now
        job.error = "cancelled by request"
        return
    if not ok:
        job.status, job.finished_at = JobStatus.FAILED, now
        job.error = "; ".join(f"restart {r.restart}: {r.error or r.status}" for r in runs)
        return
    policies = {
        p.run_id: p.id
        for p in session.scalars(select(PolicyRecord).where(PolicyRecord.job_id == job_id))
    }
    per_restart = [
        {
            "restart": r.restart,
            "seed": r.seed,
            "env_steps": r.env_steps,
            "wall_s": r.wall_s,
            "policy_id": policies.get(r.id),
            "stop": stop_of(r),
            **(r.metrics or {}),  # never empty: `ok` holds only runs with metrics
        }
        for r in ok
    ]
    max_steps = int(job.spec.body["max_steps"])
    s = score(per_restart, max_steps)
    best = max(per_restart, key=lambda m: (m["success_rate"], -m["mean_steps"], m["mean_reward"]))
    metrics = aggregate(per_restart)
    filed = file_result(session, job, s, metrics)
    recall = recalled(job, per_restart)
    if recall and "recall" not in filed.provenance:  # the library's memory answered: say so
        filed.provenance = {**filed.provenance, "recall": recall}
    job.result = {
        "restarts": per_restart,
        "failed_restarts": [{"restart": r.restart, "error": r.error} for r in runs if r not in ok],
        "aggregate": metrics,
        "score": s.to_dict(),
        "policy_id": best["policy_id"],
        "evaluation": {"episodes": job.eval_episodes, "seeds": "validation"},
        "case": {"id": filed.case_id, "outcome": filed.outcome, "reason": filed.reason},
        **({"recall": recall} if recall else {}),
    }
    job.status, job.finished_at = JobStatus.SUCCEEDED, now


def stop_of(run: Run) -> dict[str, Any]:
    """Why a finished run stopped training and at how many env steps (its confirmations are in
    the run's progress)."""
    stop = (run.progress or {}).get("stop") or {}
    return {k: stop[k] for k in ("reason", "env_steps", "target") if k in stop}


def recalled(job: Job, per_restart: list[dict[str, Any]]) -> dict[str, Any] | None:
    """When every restart kept its starting policy untrained (it met the target already): the
    case library's memory answered the job directly, and its result says so."""
    if not per_restart or any(r["stop"].get("reason") != "recalled" for r in per_restart):
        return None
    warm = (job.selection or {}).get("warm_start") or {}
    return {
        "policy_id": warm.get("policy_id"),
        "case_id": warm.get("case_id"),
        "why": f"the starting policy met the target of {(job.target or {}).get('success_rate'):g} % "
        "on fresh validation episodes, so no restart trained",
    }


def stale_runs(session: Session) -> list[Run]:
    """Running runs silent for COGRL_HEARTBEAT_TIMEOUT_S by the database's clock, locked for the
    caller's transaction. A run whose worker is beating right now is skipped (SKIP LOCKED), and a
    beat that committed after this statement's snapshot is re-read under the lock, where the row
    is no longer stale: so the reaper never requeues a run over a heartbeat it did not see."""
    timeout = get_settings().heartbeat_timeout_s
    q = (
        select(Run)
        .where(Run.status == RunStatus.RUNNING, Run.heartbeat_at < db_ago(timeout))
        .with_for_update(skip_locked=True)
    )
    return list(session.scalars(q))


def undispatched_runs(session: Session, older_than_s: float = 5.0) -> list[Run]:
    """Queued runs no message was sent for (the broker was down): the outbox the reaper empties."""
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    q = (
        select(Run)
        .join(Job)
        .where(Run.status == RunStatus.QUEUED, Run.dispatched_at.is_(None), Job.created_at < cutoff)
    )
    return list(session.scalars(q))


def lost_runs(session: Session, held: queue.Held) -> list[Run]:
    """Queued runs sent more than COGRL_REDISPATCH_AFTER_S ago whose message the broker no longer
    has ready, nor delivered within that time: it was lost (a restarted broker, a worker killed
    before its claim). Each is sent once more; its new message is then held, so it is not sent
    a third time while it waits, and a late copy of the old one is absorbed by claim_run.

    `dispatched_at` is stamped and judged by the database's clock. Redis's unacked times are the
    consuming worker's clock; they are compared with the database's, so a skewed worker can at
    worst have a run sent once more, which claim_run absorbs."""
    after = get_settings().redispatch_after_s
    q = select(Run).where(
        Run.status == RunStatus.QUEUED,
        Run.dispatched_at.is_not(None),
        Run.dispatched_at < db_ago(after),
    )
    now = session.scalar(select(db_now()))
    assert now is not None  # a SELECT of one expression returns one row
    fresh_delivery = now.timestamp() - after
    return [
        r
        for r in session.scalars(q)
        if r.id not in held.ready and held.unacked_since.get(r.id, 0.0) < fresh_delivery
    ]
