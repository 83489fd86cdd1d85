"""Produce: file evaluated results into the case library, keeping every competitor and why.

A configuration is (algorithm, hyperparameters, budget): results of the same configuration for
the same case pool their restarts (`Score.pooled`). A result of the incumbent's own configuration
is a re-test: it updates the incumbent's evidence, and when that lowers it (the incumbent had been
lucky) the best other configuration in the case's history is recalled and replaces it if it now
clears the rule. Any other result challenges the incumbent by `evaluation.beats`.

Every write to a case goes through this module or app.library.curation, and each one calls
`bump`, so the matchers of every process refresh (app.library.matcher).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import delete, insert, select, update
from sqlalchemy.orm import Session

from app.db import utcnow
from app.library.configuration import Configuration, is_warm
from app.library.features import FEATURE_VERSION, extract
from app.library.scoring import Score, beats, pool_metrics
from app.models import Case, CaseResult, Job, LibraryChange, LibraryState, new_id
from app.scenarios.service import load

ORIGIN_OF_PURPOSE = {"online": "online", "self_learning": "self_learning", "seed": "seeded"}


# A change that touches more cases than this is logged without its ids: a full reload is cheaper.
LOGGED_IDS = 10_000
# Change-log rows kept; a matcher further behind than this reloads in full.
KEEP_CHANGES = 1000


def bump(session: Session, case_ids: Iterable[str] | None = None) -> None:
    """The library changed: every matcher refreshes on its next selection.

    `case_ids` are the cases this transaction inserted, updated or deleted; a matcher then reads only
    those rows. None (the default, for bulk writes) makes every matcher reload in full.
    """
    token, now = new_id(), utcnow()
    # The UPDATE takes library_state's row lock until commit, so versions commit in order.
    version = session.scalar(
        update(LibraryState)
        .where(LibraryState.id == 1)
        .values(version=LibraryState.version + 1, token=token, changed_at=now)
        .returning(LibraryState.version)
    )
    if version is None:  # no library_state row (a database not built by the migrations)
        return
    ids = sorted(set(case_ids)) if case_ids is not None else None
    session.execute(
        insert(LibraryChange).values(
            version=version,
            token=token,
            case_ids=ids if ids is None or len(ids) <= LOGGED_IDS else None,
            changed_at=now,
        )
    )
    if version % 100 == 0:
        session.execute(
            delete(LibraryChange).where(LibraryChange.version <= version - KEEP_CHANGES)
        )


_STATE = select(LibraryState.version, LibraryState.token).where(LibraryState.id == 1)


def state(session: Session) -> tuple[int, str]:
    """The library's (version, token): one primary-key read (its statement built once, as
    every request runs it)."""
    row = session.execute(_STATE).first()
    return (row[0], row[1]) if row is not None else (0, "none")


def state_token(session: Session) -> str:
    return state(session)[1]


def result_configuration(r: CaseResult) -> Configuration:
    return Configuration.of(r, r.budget_env_steps, is_warm(r.provenance))


def result_key(r: CaseResult) -> str:
    return result_configuration(r).key()


def result_score(r: CaseResult) -> Score:
    return Score(r.score, r.score_std, r.restarts)


def history(session: Session, case_id: str) -> list[CaseResult]:
    """Every result that competed for the case, oldest first."""
    return list(
        session.scalars(
            select(CaseResult)
            .where(CaseResult.case_id == case_id)
            .order_by(CaseResult.created_at, CaseResult.id)
        )
    )


@dataclass(frozen=True)
class Evidence:
    """Everything a case has seen of one configuration, pooled over its results."""

    score: Score
    metrics: dict[str, Any]
    latest: CaseResult

    def add(self, score: Score, metrics: dict[str, Any], latest: CaseResult) -> Evidence:
        return Evidence(
            self.score.pooled(score),
            pool_metrics(self.metrics, self.score.restarts, metrics, score.restarts),
            latest,
        )


def evidence(results: list[CaseResult]) -> dict[str, Evidence]:
    """Pooled score and metrics of each configuration, with its latest result."""
    out: dict[str, Evidence] = {}
    for r in results:
        key = result_key(r)
        out[key] = (
            out[key].add(result_score(r), r.metrics, r)
            if key in out
            else Evidence(result_score(r), r.metrics, r)
        )
    return out


def incumbent_key(session: Session, case: Case) -> str:
    best = session.get(CaseResult, case.best_result_id) if case.best_result_id else None
    if best is None:
        return Configuration.of(case).key()
    return result_key(best)


def set_score(case: Case, score: Score) -> None:
    case.score, case.score_std, case.restarts, case.score_lower = (
        score.mean,
        score.std,
        score.restarts,
        score.lower,
    )


def set_choice(case: Case, result: CaseResult, score: Score, metrics: dict[str, Any]) -> None:
    """The case's (a*, lambda*) becomes the result's configuration, with its pooled score."""
    Configuration.of(result).onto(case)
    set_score(case, score)
    case.metrics, case.best_result_id, case.improved_at = metrics, result.id, utcnow()


def job_provenance(job: Job) -> dict[str, Any]:
    sel = job.selection or {}
    return {
        "purpose": job.purpose,
        "job_id": job.id,
        "selection": {
            "source": sel.get("source"),
            "reason": sel.get("reason"),
            "confidence": sel.get("confidence"),
            "user_overrides": sel.get("user_overrides", []),
            "neighbours": [
                {"case_id": n["case_id"], "distance": n["distance"]}
                for n in sel.get("neighbours", [])
            ],
        },
        **({"proposal": sel["proposal"]} if sel.get("proposal") else {}),
        **({"target": sel["target"]} if sel.get("target") else {}),
        **({"budget": sel["budget"]} if sel.get("budget") else {}),
        **({"warm_start": sel["warm_start"]} if sel.get("warm_start") else {}),
    }


def file_result(session: Session, job: Job, score: Score, metrics: dict[str, Any]) -> CaseResult:
    """Record the job's result for its spec's case; replace the case's choice only if it is better."""
    existing = session.scalar(select(CaseResult).where(CaseResult.job_id == job.id))
    if existing is not None:  # a second delivery of the same job: one effect
        return existing
    origin = ORIGIN_OF_PURPOSE.get(job.purpose, "online")
    case = session.scalar(select(Case).where(Case.spec_id == job.spec_id).with_for_update(of=Case))
    configuration = Configuration.of(job)
    result = CaseResult(
        id=new_id(),
        job_id=job.id,
        **configuration.columns(),
        score=score.mean,
        score_std=score.std,
        restarts=score.restarts,
        budget_env_steps=job.budget_env_steps,
        metrics=metrics,
        outcome="",
        reason="",
        provenance=job_provenance(job),
    )
    if case is None:
        case = Case(
            spec_id=job.spec_id,
            feature_version=FEATURE_VERSION,
            features=extract(load(job.spec)),
            origin=origin,
            **configuration.columns(),
            score=0.0,
            score_std=0.0,
            restarts=0,
            metrics={},
        )
        session.add(case)
        session.flush()
        result.case_id, result.outcome, result.reason = (
            case.id,
            "first",
            "first result for this scenario",
        )
        session.add(result)
        session.flush()
        set_choice(case, result, score, metrics)
    else:
        past = evidence(history(session, case.id))
        inc_key, new_key = incumbent_key(session, case), result_key(result)
        mine = (
            past[new_key].add(score, metrics, result)
            if new_key in past
            else Evidence(score, metrics, result)
        )
        pooled = mine.score
        earlier = (
            f" (pooled with {pooled.restarts - score.restarts} earlier restart(s))"
            if new_key in past
            else ""
        )
        result.case_id = case.id
        session.add(result)
        session.flush()
        if new_key == inc_key:
            result.outcome = "retested"
            result.reason = (
                f"re-test of the incumbent: {score.restarts} more restart(s), its mean goes from "
                f"{case.score:.4f} to {pooled.mean:.4f} over {pooled.restarts}"
            )
            set_score(case, pooled)
            case.metrics = mine.metrics
            result.reason += recall(
                session, case, {k: v for k, v in past.items() if k != inc_key}, pooled
            )
        else:
            incumbent = Score(case.score, case.score_std, case.restarts)
            replace, why = beats(pooled, incumbent)
            result.outcome, result.reason = (
                ("replaced" if replace else "kept_incumbent"),
                why + earlier,
            )
            if replace:
                set_choice(case, result, pooled, mine.metrics)
                if origin != "online":
                    case.origin = origin
        case.features, case.feature_version = extract(load(job.spec)), FEATURE_VERSION
    case.updated_at = utcnow()
    bump(session, [case.id])
    session.flush()
    return result


def recall(session: Session, case: Case, others: dict[str, Evidence], incumbent: Score) -> str:
    """After a re-test: the historical results of the case compete again with the updated incumbent."""
    if not others:
        return ""
    best = max(others.values(), key=lambda e: e.score.lower)
    replace, why = beats(best.score, incumbent)
    if not replace:
        return f"; the best other configuration in the case's history (result {best.latest.id}) still does not win: {why}"
    set_choice(case, best.latest, best.score, best.metrics)
    return f"; recalled from the history, the configuration of result {best.latest.id} replaces it: {why}"
