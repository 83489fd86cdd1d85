"""Celery tasks. They take ids, never objects; the database owns every state."""

from __future__ import annotations

import logging

from app import jobs
from app.cognition import self_learning
from app.db import session_factory
from app.queue import REAP, SELF_LEARNING_ADVANCE, SELF_LEARNING_START, TRAIN_RUN, celery_app, dispatch
from worker.runner import run_training

log = logging.getLogger("cogrl.worker")
app = celery_app()


@app.task(name=TRAIN_RUN, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
def train_run(run_id: str) -> str:
    """Train and evaluate one restart; idempotent by run id."""
    outcome = run_training(run_id)
    close_cycle_after(run_id)
    return outcome


def close_cycle_after(run_id: str) -> None:
    """A self-learning candidate's last run closes its cycle here, so no process waits for it."""
    try:
        with session_factory()() as session, session.begin():
            closed = self_learning.after_run(session, run_id)
        if closed:
            log.info("self-learning cycle(s) closed: %s", ", ".join(closed))
    except Exception:  # the beat's advance task closes it later
        log.exception("closing the cycle after run %s failed", run_id)


@app.task(name=SELF_LEARNING_START, ignore_result=True)
def self_learning_start() -> str | None:
    """Beat: start a self-learning cycle with the settings' plan, unless one is under way."""
    with session_factory()() as session:
        if not self_learning.has_active_cases(session):
            log.info("self-learning: the library has no active case yet")
            return None
        try:
            cycle, run_ids = self_learning.start_cycle(session, plan=self_learning.make_plan(), trigger="beat",
                                                       actor="beat")
        except self_learning.CycleBusy as exc:
            session.rollback()
            log.info("self-learning: not starting a cycle: %s", exc)
            return None
        session.commit()
        self_learning.send_runs(session, run_ids)
        log.info("self-learning cycle %s started with %d candidate(s)", cycle.id, len(cycle.candidates))
        return cycle.id


@app.task(name=SELF_LEARNING_ADVANCE, ignore_result=True)
def self_learning_advance() -> list[str]:
    """Beat: close the cycles whose candidate jobs are all over (or that ran past their timeout)."""
    with session_factory()() as session, session.begin():
        return self_learning.advance(session)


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
