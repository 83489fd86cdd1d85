"""One restart, start to finish: claim, train with progress and checkpoints, evaluate, store."""

from __future__ import annotations

import logging
import time
import traceback
from typing import Any

from app import jobs, specs
from app.db import session_factory
from app.models import Artifact, Job, Run
from app.settings import get_settings
from sim.evaluation import validation_seeds
from worker.algorithms import evaluate, load_policy, train
from worker.algorithms.common import Cancelled, Progress
from worker.recording import record_episode, store_episode

log = logging.getLogger("cogrl.worker")
PROGRESS_EVERY_S = 1.0


class RunCheckpoint:
    """A run's rolling checkpoint, kept in the database so any host can resume it."""

    def __init__(self, run_id: str, job_id: str) -> None:
        self.run_id, self.job_id = run_id, job_id

    def load(self) -> bytes | None:
        with session_factory()() as session:
            run = session.get(Run, self.run_id)
            art = session.get(Artifact, run.checkpoint_id) if run and run.checkpoint_id else None
            return art.content if art else None

    def save(self, blob: bytes) -> None:
        with session_factory()() as session, session.begin():
            run = session.get(Run, self.run_id)
            if run is None or run.status != "running":
                return
            art = jobs.save_artifact(session, kind="checkpoint", content=blob, filename=f"checkpoint-{run.id}.pt",
                                     media_type="application/octet-stream", job_id=self.job_id, run_id=run.id,
                                     artifact_id=run.checkpoint_id)
            run.checkpoint_id = art.id


class Reporter:
    """Progress to the run's row at most once a second (and at every curve point); stops on cancel."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.last = 0.0
        self.latest_eval: dict[str, Any] | None = None

    def __call__(self, p: Progress) -> None:
        if p.evaluation is not None:
            self.latest_eval = p.evaluation
        now = time.monotonic()
        if p.evaluation is None and now - self.last < PROGRESS_EVERY_S and p.env_steps < p.budget:
            return
        self.last = now
        body = {"fraction": round(p.env_steps / p.budget, 4), "metrics": _finite(p.metrics), "evaluation": self.latest_eval}
        with session_factory()() as session, session.begin():
            stop = jobs.record_progress(session, self.run_id, p.env_steps, p.updates, body)
        if stop:
            raise Cancelled()


def _finite(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (v if v == v and abs(v) != float("inf") else None) for k, v in d.items()}


def run_training(run_id: str) -> str:
    settings = get_settings()
    with session_factory()() as session, session.begin():
        run = jobs.claim_run(session, run_id, jobs.worker_name())
        if run is None:
            return "skipped"
        job = session.get(Job, run.job_id)
        assert job is not None
        if job.cancel_requested:
            jobs.finish_run(session, run, "cancelled", error="cancelled before it started")
            return "cancelled"
        spec = specs.load(job.spec)
        algorithm, hp, budget, seed = job.algorithm, dict(job.hyperparameters), job.budget_env_steps, run.seed
        episodes, job_id = job.eval_episodes, job.id
    log.info("run %s (job %s, restart %s): %s for %d env steps", run_id, job_id, run.restart, algorithm, budget)
    try:
        outcome = train(spec, algorithm, hp, budget, seed, Reporter(run_id), RunCheckpoint(run_id, job_id))
        result, _ = evaluate(load_policy(outcome.policy_blob), spec, episodes, validation_seeds(episodes))
        files = record_episode(outcome.policy_blob, spec)
    except Cancelled:
        with session_factory()() as session, session.begin():
            jobs.finish_run(session, session.get(Run, run_id), "cancelled", error="cancelled by request")
        return "cancelled"
    except Exception as exc:  # a crash in training: retry while attempts remain, then fail
        log.exception("run %s failed", run_id)
        error = f"{type(exc).__name__}: {exc}"
        with session_factory()() as session, session.begin():
            run = session.get(Run, run_id)
            retry = jobs.requeue_run(session, run, error)
            if not retry:
                jobs.finish_run(session, run, "failed", error=error + "\n" + traceback.format_exc(limit=3))
        if retry:
            from app.queue import dispatch

            dispatch(run_id)
        return "failed"
    with session_factory()() as session, session.begin():
        store_episode(session, files, job_id, run_id)
        jobs.finish_run(session, session.get(Run, run_id), "succeeded", metrics=result.summary(), curve=outcome.curve,
                        policy_blob=outcome.policy_blob, wall_s=outcome.wall_s, env_steps=outcome.env_steps)
    log.info("run %s succeeded: %s", run_id, result.summary())
    return "succeeded"
