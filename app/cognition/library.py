"""Produce: file an evaluated result into the case library, keeping every competitor."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.cognition.evaluation import Score, beats
from app.cognition.features import FEATURE_VERSION, extract
from app.db import utcnow
from app.models import Case, CaseResult, Job
from app.specs import load


def file_result(
    session: Session,
    job: Job,
    score: Score,
    metrics: dict[str, Any],
    origin: str = "online",
) -> CaseResult:
    """Record the job's result for its spec's case; replace the case's choice only if it is better."""
    existing = session.scalar(select(CaseResult).where(CaseResult.job_id == job.id))
    if existing is not None:  # a second delivery of the same job: one effect
        return existing
    spec = load(job.spec)
    case = session.scalar(select(Case).where(Case.spec_id == job.spec_id).with_for_update(of=Case))
    result = CaseResult(
        job_id=job.id, algorithm=job.algorithm, hyperparameters=job.hyperparameters,
        score=score.mean, score_std=score.std, restarts=score.restarts,
        budget_env_steps=job.budget_env_steps, metrics=metrics, outcome="", reason="",
    )
    if case is None:
        case = Case(
            spec_id=job.spec_id, feature_version=FEATURE_VERSION, features=extract(spec),
            algorithm=job.algorithm, hyperparameters=job.hyperparameters, score=score.mean,
            score_std=score.std, metrics=metrics, restarts=score.restarts, origin=origin,
        )
        session.add(case)
        session.flush()
        result.outcome, result.reason = "first", "first result for this scenario"
        replace = True
    else:
        incumbent = Score(case.score, case.score_std, case.restarts)
        replace, result.reason = beats(score, incumbent)
        result.outcome = "replaced" if replace else "kept_incumbent"
    result.case_id = case.id
    session.add(result)
    session.flush()
    if replace:
        case.algorithm, case.hyperparameters = job.algorithm, job.hyperparameters
        case.score, case.score_std, case.restarts, case.metrics = score.mean, score.std, score.restarts, metrics
        case.best_result_id = result.id
        case.improved_at = utcnow()
        if case.origin != origin and result.outcome == "replaced":
            case.origin = origin
    case.updated_at = utcnow()
    return result
