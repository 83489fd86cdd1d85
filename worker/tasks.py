"""Celery tasks. They take ids, never objects; the database owns every state."""

from __future__ import annotations

import logging

from app import jobs
from app.db import session_factory
from app.queue import REAP, TRAIN_RUN, celery_app, dispatch
from worker.runner import run_training

log = logging.getLogger("cogrl.worker")
app = celery_app()


@app.task(name=TRAIN_RUN, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def train_run(run_id: str) -> str:
    """Train and evaluate one restart; idempotent by run id."""
    return run_training(run_id)


@app.task(name=REAP, ignore_result=True)
def reap() -> dict[str, int]:
    """Housekeeping on beat: requeue runs whose worker died, send runs that never reached the broker."""
    requeued = failed = sent = 0
    with session_factory()() as session:
        for run in jobs.stale_runs(session):
            if jobs.requeue_run(session, run, error="worker stopped reporting"):
                requeued += 1
            else:
                jobs.finish_run(session, run, "failed", error=f"worker lost {run.attempts} time(s)")
                failed += 1
        session.commit()
        for run in jobs.undispatched_runs(session):
            try:
                dispatch(run.id)
            except Exception:
                log.warning("broker unreachable; run %s stays queued", run.id)
                break
            jobs.mark_dispatched(session, [run.id])
            session.commit()
            sent += 1
    if requeued or failed or sent:
        log.info("reaper: requeued %d, failed %d, sent %d", requeued, failed, sent)
    return {"requeued": requeued, "failed": failed, "sent": sent}
