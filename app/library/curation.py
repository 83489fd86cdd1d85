"""Curating the library: quarantine and restore with an audit trail, export and import between
deployments, and seeding a starting library by training on the paper's presets.

The export is JSON lines: a header line, then one line per case with its spec, the case, every
result that competed for it and its audit trail. Import deduplicates by the spec's canonical hash
(a case that exists here is left alone), marks new cases origin 'imported', re-extracts features
at this deployment's version, and keeps the results' history with where they came from.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.errors import Conflict, Invalid
from app.library.control import parse_choice
from app.library.features import FEATURE_VERSION, extract
from app.library.scoring import SCORE_MAX, Score
from app.library.service import bump, history
from app.models import Case, CaseEvent, CaseResult, new_id
from app.scenarios import service as specs
from sim.spec import ScenarioSpec, SpecError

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
    """A line of an export that cannot be imported; the message names the line, the case and the field."""


class _Record(BaseModel):
    # An export is data from another deployment, checked as strictly as a request: no NaN, no
    # bool for a count, no field of another type. Fields a later format adds are ignored.
    model_config = ConfigDict(strict=True, allow_inf_nan=False, extra="ignore")


# No restart reaches SCORE_MAX (an episode takes a step at least), so a mean's rounding cannot either.
ScoreValue = Annotated[float, Field(ge=0.0, le=SCORE_MAX)]
Count = Annotated[int, Field(ge=1, le=2**31 - 1)]  # an INTEGER column
AlgorithmName = Annotated[str, Field(min_length=1, max_length=32)]


class _SpecRecord(_Record):
    body: dict[str, Any]


class _Configuration(_Record):
    """What a case and each of its results have alike: a configuration and how it scored (the
    part _checked validates as a job's body is validated)."""

    id: str | None = None
    algorithm: AlgorithmName
    hyperparameters: dict[str, Any]
    score: ScoreValue
    score_std: ScoreValue
    restarts: Count
    metrics: dict[str, Any]
    created_at: datetime | None = None


class _CaseRecord(_Configuration):
    origin: str | None = None
    status: Literal["active", "quarantined"] = "active"
    best_result_id: str | None = None
    improved_at: datetime | None = None


class _ResultRecord(_Configuration):
    job_id: str | None = None
    budget_env_steps: Count
    outcome: Literal["first", "replaced", "kept_incumbent", "retested", "imported"]
    reason: str
    provenance: dict[str, Any] | None = None


class _EventRecord(_Record):
    action: Literal["quarantine", "restore", "import"]
    actor: str = Field(max_length=64)
    reason: str
    created_at: datetime | None = None


class _CaseLine(_Record):
    spec: _SpecRecord
    case: _CaseRecord
    results: list[_ResultRecord] = []
    events: list[_EventRecord] = []


def _nonfinite(value: Any, path: str) -> str | None:
    """The path of the first NaN or infinity in a JSON value (metrics hold nested numbers)."""
    if isinstance(value, float) and not math.isfinite(value):
        return path
    items = (
        value.items()
        if isinstance(value, dict)
        else enumerate(value)
        if isinstance(value, list)
        else ()
    )
    return next((p for k, v in items if (p := _nonfinite(v, f"{path}.{k}"))), None)


def _checked(line: str) -> tuple[ScenarioSpec, _CaseLine]:
    """One case line, validated as the API validates what it stores; LibraryFileError's text is
    'field: what is wrong' (the caller adds the line and the case)."""
    try:
        rec = _CaseLine.model_validate_json(line)
    except ValidationError as exc:
        e = exc.errors()[0]
        where = ".".join(str(p) for p in e["loc"]) or "record"
        raise LibraryFileError(f"{where}: {e['msg']}") from exc
    try:
        spec = ScenarioSpec.from_dict(rec.spec.body)
    except SpecError as exc:
        raise LibraryFileError(f"spec.body.{exc.field}: {exc.message}") from exc
    configurations: list[tuple[str, _Configuration]] = [("case", rec.case)]
    configurations += [(f"results.{i}", r) for i, r in enumerate(rec.results)]
    for where, c in configurations:
        try:
            # The check a job's body gets (POST /v1/jobs): a known algorithm, and hyperparameters
            # its model accepts, each within its bounds. The full set is stored, defaults filled in.
            c.hyperparameters = parse_choice(c.algorithm, c.hyperparameters)
        except Invalid as exc:
            first = exc.errors()[0]
            field = ".".join(str(p) for p in first["loc"])
            raise LibraryFileError(f"{where}.{field}: {first['msg']}") from exc
        if bad := _nonfinite(c.metrics, f"{where}.metrics"):
            raise LibraryFileError(f"{bad}: not a finite number")
    return spec, rec


def import_lines(
    session: Session, lines: Iterable[str], *, actor: str, source: str
) -> dict[str, int]:
    """Import an export; returns how many cases were imported and how many already existed here.
    All or nothing: every line is checked before the first is written, and one that fails raises
    LibraryFileError naming its line, its case (numbered from 1) and the field."""
    it = iter(enumerate(lines, start=1))
    _, first = next(it, (1, ""))
    try:
        header = json.loads(first)
    except ValueError:
        header = None
    if not isinstance(header, dict) or header.get("format") != EXPORT_FORMAT:
        raise LibraryFileError(f"line 1: not a {EXPORT_FORMAT} export")
    checked: list[tuple[ScenarioSpec, _CaseLine]] = []
    for number, line in it:
        if not line.strip():
            continue
        try:
            checked.append(_checked(line))
        except LibraryFileError as exc:
            raise LibraryFileError(f"line {number} (case {len(checked) + 1}): {exc}") from exc
    counts = {"imported": 0, "existing": 0, "results": 0}
    imported: list[str] = []
    for spec, rec in checked:
        row = specs.store(session, spec)
        if session.scalar(select(Case.id).where(Case.spec_id == row.id)) is not None:
            counts["existing"] += 1
            continue
        imported.append(_import_case(session, row.id, spec, rec, actor=actor, source=source))
        counts["results"] += len(rec.results)
        counts["imported"] += 1
    if imported:
        bump(session, imported)
    session.flush()
    return counts


def _when(value: datetime | None) -> datetime:
    return value or utcnow()


def _import_case(
    session: Session,
    spec_id: str,
    spec: ScenarioSpec,
    rec: _CaseLine,
    *,
    actor: str,
    source: str,
) -> str:
    """Insert one checked case with its results and events; returns its id."""
    c = rec.case
    score = Score(c.score, c.score_std, c.restarts)
    case = Case(
        id=new_id(),
        spec_id=spec_id,
        feature_version=FEATURE_VERSION,
        features=extract(spec),
        algorithm=c.algorithm,
        hyperparameters=c.hyperparameters,
        score=score.mean,
        score_std=score.std,
        score_lower=score.lower,
        restarts=score.restarts,
        metrics=c.metrics,
        origin="imported",
        status=c.status,
        created_at=_when(c.created_at),
        improved_at=_when(c.improved_at),
    )
    session.add(case)
    session.flush()
    for r in rec.results:
        new = CaseResult(
            id=new_id(),
            case_id=case.id,
            job_id=None,
            **{k: getattr(r, k) for k in _RESULT_FIELDS},
            provenance={
                **(r.provenance or {}),
                "imported_from": {"source": source, "result_id": r.id, "job_id": r.job_id},
            },
            created_at=_when(r.created_at),
        )
        session.add(new)
        if r.id is not None and r.id == c.best_result_id:
            case.best_result_id = new.id
    for e in rec.events:
        session.add(
            CaseEvent(
                case_id=case.id,
                action=e.action,
                actor=e.actor,
                reason=e.reason,
                created_at=_when(e.created_at),
            )
        )
    session.add(
        CaseEvent(
            case_id=case.id,
            action="import",
            actor=actor,
            reason=f"imported from {source} (was case {c.id}, origin {c.origin})",
        )
    )
    session.flush()
    return case.id
