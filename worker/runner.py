"""One restart, start to finish: claim, train with progress and checkpoints, evaluate, store.

While a run trains, a heartbeat thread stamps its row every COGRL_HEARTBEAT_INTERVAL_S whatever
training is doing, so a silent row means a dead worker, not a slow step. The row names its
worker (host:pid:nonce); every write is conditional on that name, so a worker whose run was
taken over (it was presumed dead) stops instead of writing over the new holder.

Training never waits for the database: while it is away, beats, progress and checkpoints are
skipped (the next one carries the newest state) and the steps that file work (claim, result,
requeue) wait for it up to COGRL_DB_PATIENCE_S.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any, TypeVar

from celery.exceptions import SoftTimeLimitExceeded

from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactCorrupt, ArtifactKind, artifact_bytes
from app.artifacts.store import ObjectMissing, StoreError
from app.db import session_factory
from app.errors import TRANSIENT_DB_ERRORS
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.models import Artifact, Job, PolicyRecord, Run, RunStatus
from app.scenarios import service as specs
from app.self_learning import pruning
from app.settings import get_settings
from learn.common import Cancelled, Progress, StopRule
from learn.registry import InvalidRun
from learn.training import evaluate, load_policy, train
from sim.evaluation import validation_seeds
from worker.attention_maps import attention_maps, store_attention
from worker.export import store_exports, try_export
from worker.recording import record_episode, store_episode
from worker.tracking import Tracker, start_tracking, tracked_files

log = logging.getLogger("cogrl.worker")
PROGRESS_EVERY_S = 1.0
T = TypeVar("T")

# Set by the worker's main process when it is told to shut down (worker/celery_app.py). Shared
# memory created before the pool forks, so every pool child sees it at its next progress report.
DRAINING = multiprocessing.RawValue("b", 0)


class Preempted(Exception):
    """The worker is shutting down: hand the run back to the queue."""


class Superseded(Exception):
    """Another worker holds this run now (we were presumed dead): stop without writing."""


def with_db_retry(fn: Callable[[], T], what: str) -> T:
    """Run a database step, retrying while the database is away (a restart, a failover, a killed
    connection); the pool's pre-ping reconnects. Past COGRL_DB_PATIENCE_S the error propagates.
    Retries come at most 5 s apart, so a step lands within 5 s of the database's return."""
    patience = get_settings().db_patience_s
    started = time.monotonic()
    delay, failures = 0.2, 0
    while True:
        try:
            result = fn()
        except TRANSIENT_DB_ERRORS as exc:
            if time.monotonic() - started > patience:
                raise
            if failures == 0 or delay == 5.0:  # the first failure, then every 5 s at most
                log.warning("%s: database unavailable (%s); retrying", what, type(exc).__name__)
            failures += 1
            time.sleep(delay)
            delay = min(delay * 2, 5.0)
            continue
        if failures:
            log.info("%s: database back after %.1f s", what, time.monotonic() - started)
        return result


class Heartbeat(threading.Thread):
    """Beats a claimed run's row, stamped by the database's clock (app.db.db_now). A beat that
    fails (the database is away) is simply tried again next interval: the reaper gives every run
    one heartbeat timeout after its own return to the database (worker.tasks.reap), and a beat
    comes within an interval of that return."""

    def __init__(self, run_id: str, worker: str, interval_s: float) -> None:
        super().__init__(name=f"heartbeat-{run_id}", daemon=True)
        self.run_id, self.worker, self.interval_s = run_id, worker, interval_s
        self.stopping = threading.Event()
        self.lost = False

    def run(self) -> None:
        failing_since: float | None = None
        while not self.stopping.wait(self.interval_s):
            try:
                with session_factory()() as session, session.begin():
                    ours = job_runs.heartbeat(session, self.run_id, self.worker)
            except Exception as exc:  # the database is away: beat again next time
                if failing_since is None:
                    failing_since = time.monotonic()
                    log.warning("heartbeat of run %s failed: %s", self.run_id, type(exc).__name__)
                continue
            if failing_since is not None:
                log.info(
                    "heartbeat of run %s: database back after %.1f s, run still ours: %s",
                    self.run_id,
                    time.monotonic() - failing_since,
                    ours,
                )
                failing_since = None
            if not ours:
                self.lost = True
                return

    def stop(self) -> None:
        self.stopping.set()


class RunCheckpoint:
    """A run's rolling checkpoint, in the artifact store so any host can resume it.

    Each save goes under a new key, uploaded before the transaction that points the run's
    checkpoint row at it; the previous object is deleted once that has committed. A worker that
    dies mid-upload leaves the row on the previous, whole checkpoint."""

    def __init__(self, run_id: str, job_id: str, worker: str) -> None:
        self.run_id, self.job_id, self.worker = run_id, job_id, worker

    def load(self) -> bytes | None:
        def read() -> bytes | None:
            with session_factory()() as session:
                run = session.get(Run, self.run_id)
                art = (
                    session.get(Artifact, run.checkpoint_id) if run and run.checkpoint_id else None
                )
                if art is None:
                    return None
                try:
                    return artifact_bytes(art)
                except (ObjectMissing, ArtifactCorrupt) as exc:
                    # Resume is exact, so starting again costs time, not the result.
                    log.error(
                        "checkpoint of run %s unreadable (%s): training from 0", self.run_id, exc
                    )
                    return None

        return with_db_retry(read, f"checkpoint of run {self.run_id}")

    def save(self, blob: bytes) -> None:
        try:
            staged = artifact_store.stage(
                ArtifactKind.CHECKPOINT, self.run_id, f"checkpoint-{self.run_id}.safetensors", blob
            )
        except StoreError as exc:
            log.warning(
                "checkpoint of run %s skipped: artifact store failed (%s)", self.run_id, exc
            )
            return
        named = False  # by a row of the transaction: from then on, its end decides (service)
        try:
            with session_factory()() as session, session.begin():
                # The beat locks the row till commit, and only while the run is ours: a worker
                # superseded between a check and its write would overwrite the new holder's file.
                if not job_runs.heartbeat(session, self.run_id, self.worker):
                    artifact_store.discard(staged)
                    return
                named = True
                run = session.get(Run, self.run_id)
                assert run is not None  # the beat above matched it
                art = artifact_store.save_artifact(
                    session,
                    kind=ArtifactKind.CHECKPOINT,
                    content=staged,
                    filename=f"checkpoint-{run.id}.safetensors",
                    media_type="application/octet-stream",
                    job_id=self.job_id,
                    run_id=run.id,
                    artifact_id=run.checkpoint_id,
                )
                run.checkpoint_id = art.id
        except TRANSIENT_DB_ERRORS as exc:
            # A missed checkpoint costs only the progress since the previous one.
            if not named:
                artifact_store.discard(staged)
            log.warning(
                "checkpoint of run %s skipped: database unavailable (%s)",
                self.run_id,
                type(exc).__name__,
            )


class Reporter:
    """Progress to the run's row at most once a second (and at every curve point); stops on
    cancel, on shutdown (preempted) and when the run was taken over."""

    def __init__(
        self, run_id: str, worker: str, heart: Heartbeat, tracker: Tracker | None = None
    ) -> None:
        self.run_id, self.worker, self.heart, self.tracker = run_id, worker, heart, tracker
        self.last = 0.0
        self.last_kept = -float("inf")  # the last report kept in the run's metric series
        self.every_s = get_settings().metrics_every_s
        self.latest_eval: dict[str, Any] | None = None
        self.skipped = 0  # reports not recorded since the database went away

    def __call__(self, p: Progress) -> None:
        if self.heart.lost:
            raise Superseded()
        if DRAINING.value:
            raise Preempted()
        if p.evaluation is not None:
            self.latest_eval = p.evaluation
        now = time.monotonic()
        if p.evaluation is None and now - self.last < PROGRESS_EVERY_S and p.env_steps < p.budget:
            return
        self.last = now
        # A row of the metric series at most every metrics_every_s, at every curve point and at
        # the end: bounded by the run's wall time, whatever its speed.
        keep = (
            p.evaluation is not None
            or now - self.last_kept >= self.every_s
            or p.env_steps >= p.budget
        )
        metrics = _finite(p.metrics)
        history = metrics if keep and metrics else None
        body = {
            "fraction": round(p.env_steps / p.budget, 4),
            "metrics": metrics,
            "evaluation": self.latest_eval,
            "wall_s": round(p.wall_s, 2),
            "cap": p.budget,
            **({"stop": p.stop} if p.stop else {}),
        }
        try:
            with session_factory()() as session, session.begin():
                stop = job_runs.record_progress(
                    session, self.run_id, self.worker, p.env_steps, p.updates, body, history
                )
        except TRANSIENT_DB_ERRORS as exc:
            # Best effort: training goes on, and the next report that lands carries the newest
            # state (progress is cumulative), so nothing is buffered.
            if not self.skipped:
                log.warning("progress of run %s not recorded: %s", self.run_id, type(exc).__name__)
            self.skipped += 1
            return
        if self.skipped:
            log.info("progress of run %s recorded again (%d skipped)", self.run_id, self.skipped)
            self.skipped = 0
        if keep:
            self.last_kept = now
            if self.tracker is not None:
                if history:
                    self.tracker.metrics(history, p.env_steps)
                if p.evaluation is not None:
                    self.tracker.evaluation(p.evaluation, p.env_steps)
        if stop:
            raise Cancelled()


def _finite(d: dict[str, float]) -> dict[str, float | None]:
    return {k: (v if v == v and abs(v) != float("inf") else None) for k, v in d.items()}


def _close(run_id: str, what: str, fn: Callable[[Any, Run], None]) -> None:
    def step() -> None:
        with session_factory()() as session, session.begin():
            run = session.get(Run, run_id)
            assert run is not None  # claimed by this worker; nothing deletes a run
            fn(session, run)

    with_db_retry(step, what)


def warm_start_weights(session: Any, job: Job) -> bytes | None:
    """The policy file a job's runs start from (its warm start), or None to start at random."""
    wanted = (job.selection or {}).get("warm_start")
    if not wanted:
        return None
    policy = (
        session.get(PolicyRecord, job.warm_start_policy_id) if job.warm_start_policy_id else None
    )
    artifact = session.get(Artifact, policy.artifact_id) if policy is not None else None
    if artifact is None:  # its job was deleted since (the key is SET NULL)
        raise InvalidRun(f"the warm-start policy {wanted['policy_id']} no longer exists")
    return artifact_bytes(artifact)


def run_training(run_id: str) -> str:
    settings = get_settings()
    me = job_runs.worker_name()

    def claim() -> Run | None:
        with session_factory()() as session, session.begin():
            return job_runs.claim_run(session, run_id, me)

    run = with_db_retry(claim, f"claim of run {run_id}")
    if run is None:
        return "skipped"
    heart = Heartbeat(run_id, me, settings.heartbeat_interval_s)
    heart.start()
    try:
        return _train_claimed(run_id, me, heart)
    finally:
        heart.stop()


def _train_claimed(run_id: str, me: str, heart: Heartbeat) -> str:
    tracker: Tracker | None = None
    try:
        with session_factory()() as session:
            run = session.get(Run, run_id)
            assert run is not None  # claimed by this worker; nothing deletes a run
            job = session.get(Job, run.job_id)
            assert job is not None  # a run's job_id is a foreign key
            if job.cancel_requested:
                _close(
                    run_id,
                    "cancel",
                    lambda s, r: job_runs.finish_run(
                        s, r, RunStatus.CANCELLED, worker=me, error="cancelled before it started"
                    ),
                )
                return RunStatus.CANCELLED
            spec = specs.load(job.spec)
            algorithm, hp, budget, seed = (
                job.algorithm,
                dict(job.hyperparameters),
                job.schedule_env_steps or job.budget_env_steps,
                run.seed,
            )
            # A self-learning TPE candidate's runs are also judged by a pruner at each curve point.
            stop = StopRule(
                **(job.target or {}), cap=job.budget_env_steps, judge=pruning.judge_for(job)
            )
            episodes, job_id, restart = job.eval_episodes, job.id, run.restart
            warm_start = warm_start_weights(session, job)
            tracker = start_tracking(job, run)
        device = get_settings().device  # COGRL_DEVICE; checked when the worker started
        log.info(
            "run %s (job %s, restart %s, attempt %s): %s on %s, schedules over %d env steps, "
            "cap %d, target %s",
            run_id,
            job_id,
            restart,
            run.attempts,
            algorithm,
            device,
            budget,
            stop.cap,
            stop.success_rate,
        )
        outcome = train(
            spec,
            algorithm,
            hp,
            budget,
            seed,
            Reporter(run_id, me, heart, tracker),
            RunCheckpoint(run_id, job_id, me),
            warm_start=warm_start,
            stop=stop,
            device=device,
        )
        # The policy file holds CPU tensors: evaluating, recording and exporting it run on the CPU.
        result, _ = evaluate(
            load_policy(outcome.policy_blob), spec, episodes, validation_seeds(episodes)
        )
        files = record_episode(outcome.policy_blob, spec)
        attention = attention_maps(outcome.policy_blob, spec)
        exports = try_export(outcome.policy_blob)
    except Superseded:
        log.warning("run %s was taken over by another worker; stopping", run_id)
        return "superseded"
    except Cancelled:
        _close(
            run_id,
            "cancel",
            lambda s, r: job_runs.finish_run(
                s, r, RunStatus.CANCELLED, worker=me, error="cancelled by request"
            ),
        )
        if tracker is not None:
            tracker.finish("KILLED")
        return RunStatus.CANCELLED
    except Preempted:
        log.info("run %s preempted by worker shutdown; back to the queue", run_id)
        _requeue(
            run_id,
            me,
            "preempted by a worker shutdown; resumes from its last checkpoint",
            preempted=True,
        )
        return "preempted"
    except (InvalidRun, SoftTimeLimitExceeded) as exc:
        # Failures that a retry repeats: bad input, or a run too long for the time limit (it
        # would hit it again). They fail now, with their reason, keeping the other attempts.
        limit = get_settings().job_time_limit_s
        why = str(exc) if isinstance(exc, InvalidRun) else None  # None: the time limit
        log.warning("run %s failed, not retried: %s", run_id, why or "time limit")

        def fail(s: Any, r: Run) -> None:
            reason = why or (
                f"hit the time limit of {limit:,} s (COGRL_JOB_TIME_LIMIT_S) "
                f"at env step {r.env_steps:,}"
            )
            job_runs.finish_run(
                s,
                r,
                RunStatus.FAILED,
                worker=me,
                error=f"{reason} (not retried: it would fail again)",
            )

        _close(run_id, "failure", fail)
        if tracker is not None:
            tracker.finish("FAILED")
        return RunStatus.FAILED
    except Exception as exc:  # a crash in training: retry while attempts remain, then fail
        log.exception("run %s failed", run_id)
        error = f"{type(exc).__name__}: {exc}"
        if not _requeue(run_id, me, error):
            if tracker is not None:
                tracker.finish("FAILED")
            _close(
                run_id,
                "failure",
                lambda s, r: job_runs.finish_run(
                    s,
                    r,
                    RunStatus.FAILED,
                    worker=me,
                    error=error + "\n" + traceback.format_exc(limit=3),
                ),
            )
        return RunStatus.FAILED

    def succeed(session: Any, run: Run) -> None:
        # The beat locks the row while it is ours, so the files below are ours too or not written.
        if not job_runs.heartbeat(session, run_id, me):
            return  # taken over meanwhile: the new holder files the result
        store_episode(session, files, job_id, run_id)
        store_attention(session, attention, job_id, run_id)
        store_exports(session, exports, job_id, run_id)
        run.progress = {
            **(run.progress or {}),
            "resumed_from": outcome.resumed_from,
            "kept_at": outcome.kept_at,
            "stop": outcome.stop,
        }
        job_runs.finish_run(
            session,
            run,
            RunStatus.SUCCEEDED,
            metrics=result.summary(),
            curve=outcome.curve,
            policy_blob=outcome.policy_blob,
            wall_s=outcome.wall_s,
            env_steps=outcome.env_steps,
            worker=me,
        )

    _close(run_id, "result", succeed)
    if tracker is not None:
        tracker.finish("FINISHED", tracked_files(exports, files))
    log.info(
        "run %s succeeded (resumed from %d env steps): %s",
        run_id,
        outcome.resumed_from,
        result.summary(),
    )
    return RunStatus.SUCCEEDED


def _requeue(run_id: str, me: str, error: str, preempted: bool = False) -> bool:
    """Back to the queue (and sent at once); False when the run has no attempts left."""

    def step() -> bool:
        with session_factory()() as session:
            with session.begin():
                run = session.get(Run, run_id)
                assert run is not None  # claimed by this worker; nothing deletes a run
                ok = job_runs.requeue_run(session, run, error, worker=me, preempted=preempted)
            if ok:
                jobs.send_runs(session, [run_id])
            return ok

    return with_db_retry(step, f"requeue of run {run_id}")
