"""Curating the library: quarantine and restore with an audit trail, export and import between
deployments, and seeding a starting library by training on the paper's presets.

The export is JSON lines: a header line, then one line per case with its spec, the case, every
result that competed for it and its audit trail. Import deduplicates by the spec's canonical hash
(a case that exists here is left alone), marks new cases origin 'imported', re-extracts features
at this deployment's version, and keeps the results' history with where they came from.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app import jobs, specs
from app.cognition.control import default_portfolio
from app.cognition.features import FEATURE_VERSION, extract
from app.cognition.library import bump, history
from app.cognition.scoring import Score
from app.db import utcnow
from app.errors import Conflict
from app.models import Case, CaseEvent, CaseResult, Job, new_id
from app.schemas import Selection
from learn import registry
from sim.spec import ScenarioSpec, SpecError, preset

EXPORT_FORMAT = "cogrl-library/1"
# The scenarios the paper trains on (section 5.1, 5.2); the 10-agent ones are its robustness tests.
PAPER_PRESETS = ("formation-5", "formation-15", "containment-8", "containment-14")
_RESULT_FIELDS = (
    "algorithm",
    "hyperparameters",
    "score",
    "score_std",
    "restarts",
    "budget_env_steps",
    "metrics",
    "outcome",
    "reason",
)


def set_status(session: Session, case: Case, *, status: str, actor: str, reason: str) -> CaseEvent:
    """Quarantine ('quarantined') or restore ('active') a case, recorded in its audit trail."""
    if case.status == status:
        raise Conflict(f"case {case.id} is already {status}")
    case.status, case.updated_at = status, utcnow()
    event = CaseEvent(
        case_id=case.id,
        action="quarantine" if status == "quarantined" else "restore",
        actor=actor,
        reason=reason,
    )
    session.add(event)
    bump(session, [case.id])
    session.flush()
    return event


def events(session: Session, case_id: str) -> list[CaseEvent]:
    return list(
        session.scalars(
            select(CaseEvent)
            .where(CaseEvent.case_id == case_id)
            .order_by(CaseEvent.created_at, CaseEvent.id)
        )
    )


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value else None


def export_lines(session: Session) -> Iterator[str]:
    cases = session.scalars(select(Case).order_by(Case.created_at, Case.id)).all()
    yield json.dumps(
        {
            "format": EXPORT_FORMAT,
            "feature_version": FEATURE_VERSION,
            "exported_at": utcnow().isoformat(),
            "cases": len(cases),
        }
    )
    for c in cases:
        yield json.dumps(
            {
                "spec": {"hash": c.spec.hash, "kind": c.spec.kind, "body": c.spec.body},
                "case": {
                    "id": c.id,
                    "algorithm": c.algorithm,
                    "hyperparameters": c.hyperparameters,
                    "score": c.score,
                    "score_std": c.score_std,
                    "restarts": c.restarts,
                    "metrics": c.metrics,
                    "origin": c.origin,
                    "status": c.status,
                    "best_result_id": c.best_result_id,
                    "created_at": _iso(c.created_at),
                    "improved_at": _iso(c.improved_at),
                    "revisited_at": _iso(c.revisited_at),
                },
                "results": [
                    {
                        "id": r.id,
                        "job_id": r.job_id,
                        **{k: getattr(r, k) for k in _RESULT_FIELDS},
                        "provenance": r.provenance,
                        "created_at": _iso(r.created_at),
                    }
                    for r in history(session, c.id)
                ],
                "events": [
                    {
                        "action": e.action,
                        "actor": e.actor,
                        "reason": e.reason,
                        "created_at": _iso(e.created_at),
                    }
                    for e in events(session, c.id)
                ],
            },
            sort_keys=True,
        )


class LibraryFileError(ValueError):
    """A line of an export that cannot be imported; the message names the line and the field."""


def import_lines(
    session: Session, lines: Iterable[str], *, actor: str, source: str
) -> dict[str, int]:
    """Import an export; returns how many cases were imported and how many already existed here."""
    counts = {"imported": 0, "existing": 0, "results": 0}
    imported: list[str] = []
    it = iter(enumerate(lines, start=1))
    _, first = next(it, (1, ""))
    try:
        header = json.loads(first)
    except ValueError:
        header = None
    if not isinstance(header, dict) or header.get("format") != EXPORT_FORMAT:
        raise LibraryFileError(f"line 1: not a {EXPORT_FORMAT} export")
    for number, line in it:
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            spec = ScenarioSpec.from_dict(rec["spec"]["body"])
        except SpecError as exc:
            raise LibraryFileError(f"line {number}: spec.{exc.field}: {exc.message}") from exc
        except (ValueError, KeyError, TypeError) as exc:
            raise LibraryFileError(
                f"line {number}: not a case record ({type(exc).__name__}: {exc})"
            ) from exc
        row = specs.store(session, spec)
        if session.scalar(select(Case.id).where(Case.spec_id == row.id)) is not None:
            counts["existing"] += 1
            continue
        case_id, results = _import_case(session, row.id, spec, rec, actor=actor, source=source)
        imported.append(case_id)
        counts["results"] += results
        counts["imported"] += 1
    if imported:
        bump(session, imported)
    session.flush()
    return counts


def _when(value: str | None) -> datetime:
    return datetime.fromisoformat(value) if value else utcnow()


def _import_case(
    session: Session,
    spec_id: str,
    spec: ScenarioSpec,
    rec: dict[str, Any],
    *,
    actor: str,
    source: str,
) -> tuple[str, int]:
    """Insert one exported case with its results and events; returns its id and its result count."""
    c = rec["case"]
    score = Score(float(c["score"]), float(c["score_std"]), int(c["restarts"]))
    case = Case(
        id=new_id(),
        spec_id=spec_id,
        feature_version=FEATURE_VERSION,
        features=extract(spec),
        algorithm=c["algorithm"],
        hyperparameters=c["hyperparameters"],
        score=score.mean,
        score_std=score.std,
        score_lower=score.lower,
        restarts=score.restarts,
        metrics=c["metrics"],
        origin="imported",
        status=c.get("status", "active"),
        created_at=_when(c.get("created_at")),
        improved_at=_when(c.get("improved_at")),
    )
    session.add(case)
    session.flush()
    for r in rec.get("results", []):
        new = CaseResult(
            id=new_id(),
            case_id=case.id,
            job_id=None,
            **{k: r[k] for k in _RESULT_FIELDS},
            provenance={
                **(r.get("provenance") or {}),
                "imported_from": {
                    "source": source,
                    "result_id": r.get("id"),
                    "job_id": r.get("job_id"),
                },
            },
            created_at=_when(r.get("created_at")),
        )
        session.add(new)
        if r.get("id") == c.get("best_result_id"):
            case.best_result_id = new.id
    for e in rec.get("events", []):
        session.add(
            CaseEvent(
                case_id=case.id,
                action=e["action"],
                actor=e["actor"],
                reason=e["reason"],
                created_at=_when(e.get("created_at")),
            )
        )
    session.add(
        CaseEvent(
            case_id=case.id,
            action="import",
            actor=actor,
            reason=f"imported from {source} (was case {c.get('id')}, origin {c.get('origin')})",
        )
    )
    session.flush()
    return case.id, len(rec.get("results", []))


def seed_jobs(
    session: Session,
    *,
    presets: Iterable[str],
    algorithms: Iterable[str],
    env_steps: int,
    restarts: int,
    eval_episodes: int,
    seed: int = 0,
) -> list[Job]:
    """One job (purpose 'seed') per preset and algorithm, with the registry's defaults."""
    out = []
    for name in presets:
        spec = preset(name)
        row = specs.store(session, spec)
        for entry in default_portfolio([a for a in algorithms if a in registry.ALGORITHMS]):
            selection = Selection(
                algorithm=entry.algorithm,
                hyperparameters=entry.hyperparameters,
                source="default",
                reason=f"seeding the library: {entry.why} on preset {name}",
                confidence=0.0,
                feature_version=FEATURE_VERSION,
                features=extract(spec),
            )
            out.append(
                jobs.insert_job(
                    session,
                    spec_row=row,
                    selection=selection,
                    budget_env_steps=env_steps,
                    restarts=restarts,
                    seed=seed,
                    eval_episodes=eval_episodes,
                    purpose="seed",
                )
            )
    return out
