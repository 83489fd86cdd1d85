"""Curating the library: quarantine and restore with an audit trail, export and import between
deployments, and seeding a starting library by training on the paper's presets.

The export is JSON lines: a header line, then one line per case with its spec, the case, every
result that competed for it and its audit trail. Import deduplicates by the spec's canonical hash
(a case that exists here is left alone), marks new cases origin 'imported', re-extracts features
at this deployment's version, and keeps the results' history with where they came from.

With weights (`export_lines(with_weights=True)`), a case line also holds `policy`: the case's
incumbent policy (its champion) with its name, tags, configuration, metrics, the policy file in
base64 and the file's sha256. It is an optional member of the same `cogrl-library/1` format: an
import without it imports the cases alone, and an importer older than it ignores it (records
ignore fields they do not know). An import checks each file's sha256 before writing anything,
and stores the policy on a job of purpose 'imported' whose result names it, so that the imported
case's incumbent is that policy here too (for warm starts and the champion alias).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
from collections.abc import Iterable, Iterator
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.artifacts.service import ArtifactKind, save_artifact
from app.db import utcnow
from app.errors import Conflict, Invalid
from app.library import warm_start as warm_starts
from app.library.control import parse_choice
from app.library.features import FEATURE_VERSION, extract
from app.library.scoring import SCORE_MAX, Score
from app.library.service import bump, history
from app.models import (
    Artifact,
    Case,
    CaseEvent,
    CaseResult,
    Job,
    JobStatus,
    PolicyRecord,
    PolicyTag,
    Run,
    RunStatus,
    new_id,
)
from app.policies import service as policy_access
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


class ExportError(ValueError):
    """A row this deployment cannot export as it is; the message names it."""


def _policy_member(session: Session, policy: PolicyRecord) -> dict[str, Any]:
    """A case line's `policy`: the policy and its file, read alone (not kept in the session, so an
    export holds one file at a time)."""
    content, stored = session.execute(
        select(Artifact.content, Artifact.sha256).where(Artifact.id == policy.artifact_id)
    ).one()
    digest = hashlib.sha256(content).hexdigest()
    if digest != stored:
        raise ExportError(
            f"policy {policy.id} ({policy.name} v{policy.version}): its stored file hashes to "
            f"{digest}, its row says {stored}; not exported"
        )
    return {
        "id": policy.id,
        "name": policy.name,
        "version": policy.version,
        "tags": policy.tags,
        "job_id": policy.job_id,
        "algorithm": policy.algorithm,
        "hyperparameters": policy.hyperparameters,
        "metrics": policy.metrics,
        "observation": policy.observation,
        "published": policy.published_at is not None,
        "created_at": _iso(policy.created_at),
        "size": len(content),
        "sha256": digest,
        "weights": base64.b64encode(content).decode("ascii"),
    }


def export_lines(session: Session, *, with_weights: bool = False) -> Iterator[str]:
    """The header, then one line per case, oldest first; `with_weights`: each case's incumbent
    policy and its file too (`policy`)."""
    cases = session.scalars(select(Case).order_by(Case.created_at, Case.id)).all()
    champions = warm_starts.case_policies(session, [c.id for c in cases]) if with_weights else {}
    header: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "feature_version": FEATURE_VERSION,
        "exported_at": utcnow().isoformat(),
        "cases": len(cases),
    }
    if with_weights:
        header["policies"] = len(champions)
    yield json.dumps(header)
    for c in cases:
        champion = champions.get(c.id)
        member = {"policy": _policy_member(session, champion)} if champion is not None else {}
        yield json.dumps(
            {
                **member,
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


# safetensors refuses headers over 100 MB; a policy file stays under 512 MiB (docs/guide.md).
MAX_POLICY_BYTES = 512 * 2**20


class _PolicyRecord(_Record):
    id: str = Field(min_length=1, max_length=64)
    name: str
    version: int | None = None
    tags: list[str] = Field([], max_length=policy_access.TAGS_MAX)
    job_id: str | None = None
    algorithm: AlgorithmName
    hyperparameters: dict[str, Any]
    metrics: dict[str, Any]
    observation: Annotated[int, Field(ge=1, le=2**31 - 1)]
    published: bool = False
    created_at: datetime | None = None
    size: Annotated[int, Field(ge=1, le=MAX_POLICY_BYTES)]
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    weights: str
    _content: bytes = PrivateAttr(b"")  # the decoded file, once checked

    def title(self) -> str:
        version = f" v{self.version}" if self.version is not None else ""
        return f"policy {self.id} ({self.name}{version})"


class _CaseLine(_Record):
    spec: _SpecRecord
    case: _CaseRecord
    results: list[_ResultRecord] = []
    events: list[_EventRecord] = []
    policy: _PolicyRecord | None = None


def _file_algorithm(blob: bytes) -> str | None:
    """The algorithm a safetensors policy file's header names (learn.files writes it), read
    without torch; None when the bytes are not such a file."""
    size = int.from_bytes(blob[:8], "little") if len(blob) > 8 else 0
    if not 2 <= size <= len(blob) - 8:
        return None
    try:
        meta = json.loads(blob[8 : 8 + size]).get("__metadata__")
    except (ValueError, AttributeError):
        return None
    algorithm = meta.get("algorithm") if isinstance(meta, dict) else None
    return algorithm if isinstance(algorithm, str) else None


def _checked_policy(p: _PolicyRecord) -> None:
    """The policy's file decoded (kept as `_content`, the base64 dropped) and checked against its
    sha256 and size, its name and tags by the registry's rules; LibraryFileError naming the field
    (and, for the file, the policy)."""
    for where, problem in [
        ("policy.name", policy_access.name_problem(p.name)),
        *[(f"policy.tags.{i}", policy_access.tag_problem(t)) for i, t in enumerate(p.tags)],
    ]:
        if problem is not None:
            raise LibraryFileError(f"{where}: {problem}")
    try:
        p.hyperparameters = parse_choice(p.algorithm, p.hyperparameters)
    except Invalid as exc:
        first = exc.errors()[0]
        field = ".".join(str(part) for part in first["loc"])
        raise LibraryFileError(f"policy.{field}: {first['msg']}") from exc
    if bad := _nonfinite(p.metrics, "policy.metrics"):
        raise LibraryFileError(f"{bad}: not a finite number")
    try:
        content = base64.b64decode(p.weights, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise LibraryFileError(f"policy.weights: {p.title()}: not base64 ({exc})") from exc
    digest = hashlib.sha256(content).hexdigest()
    if digest != p.sha256 or len(content) != p.size:
        raise LibraryFileError(
            f"policy.sha256: {p.title()}: its weights ({len(content)} bytes) hash to {digest}, "
            f"the file says {p.sha256} ({p.size} bytes): refused"
        )
    if _file_algorithm(content) != p.algorithm:
        raise LibraryFileError(
            f"policy.weights: {p.title()}: not a safetensors policy file of {p.algorithm}"
        )
    p._content, p.weights = content, ""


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
    if rec.policy is not None:
        _checked_policy(rec.policy)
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
    counts = {"imported": 0, "existing": 0, "results": 0, "policies": 0}
    imported: list[str] = []
    for spec, rec in checked:
        row = specs.store(session, spec)
        if session.scalar(select(Case.id).where(Case.spec_id == row.id)) is not None:
            counts["existing"] += 1
            continue
        imported.append(_import_case(session, row.id, spec, rec, actor=actor, source=source))
        counts["results"] += len(rec.results)
        counts["imported"] += 1
        counts["policies"] += rec.policy is not None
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
    best: CaseResult | None = None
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
            case.best_result_id, best = new.id, new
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
    if rec.policy is not None:
        _import_policy(session, case, best, rec.policy, source=source)
    return case.id


def _import_policy(
    session: Session, case: Case, best: CaseResult | None, p: _PolicyRecord, *, source: str
) -> PolicyRecord:
    """Store an imported case's policy as a job's (purpose 'imported', one finished run that
    trained nothing, no owner) whose result names it, and file that job as the case's best
    result's: the case's incumbent policy here is this one, as it was there. It keeps its name
    and tags and takes the next version under that name here (its row is made now); published
    there, published here."""
    now = utcnow()
    episodes = p.metrics.get("episodes")
    eval_episodes = episodes if isinstance(episodes, int) and not isinstance(episodes, bool) else 0
    origin = {
        "source": source,
        "policy_id": p.id,
        "name": p.name,
        "version": p.version,
        "created_at": _iso(p.created_at),
    }
    job = Job(
        spec_id=case.spec_id,
        status=JobStatus.SUCCEEDED,
        purpose="imported",
        algorithm=p.algorithm,
        hyperparameters=p.hyperparameters,
        selection={
            "algorithm": p.algorithm,
            "hyperparameters": p.hyperparameters,
            "source": "imported",
            "reason": f"weights imported from {source} (policy {p.id})",
        },
        budget_env_steps=best.budget_env_steps if best is not None else 1,
        restarts=1,
        seed=0,
        eval_episodes=eval_episodes,
        owner=None,
        created_at=now,
        finished_at=now,
    )
    session.add(job)
    session.flush()
    run = Run(
        job_id=job.id,
        restart=0,
        seed=0,
        status=RunStatus.SUCCEEDED,
        metrics=p.metrics,
        finished_at=now,
    )
    session.add(run)
    session.flush()
    art = save_artifact(
        session,
        kind=ArtifactKind.POLICY,
        content=p._content,
        filename=f"policy-{run.id}.safetensors",
        media_type="application/octet-stream",
        job_id=job.id,
        run_id=run.id,
    )
    policy = PolicyRecord(
        run_id=run.id,
        job_id=job.id,
        spec_id=case.spec_id,
        name=p.name,
        algorithm=p.algorithm,
        hyperparameters=p.hyperparameters,
        metrics=p.metrics,
        artifact_id=art.id,
        observation=p.observation,
        published_at=now if p.published else None,
        published_by="import" if p.published else None,
        created_at=now,
        tag_rows=[PolicyTag(tag=t) for t in sorted(set(p.tags))],
    )
    session.add(policy)
    session.flush()
    score = Score(best.score, best.score_std, best.restarts) if best is not None else Score(0, 0, 0)
    job.result = {
        "restarts": [
            {
                "restart": 0,
                "seed": 0,
                "env_steps": 0,
                "wall_s": None,
                "policy_id": policy.id,
                "stop": {},
                **p.metrics,
            }
        ],
        "failed_restarts": [],
        "aggregate": best.metrics if best is not None else {},
        "score": score.to_dict(),
        "policy_id": policy.id,
        "evaluation": {"episodes": eval_episodes, "seeds": "validation"},
        "case": {"id": case.id, "outcome": "imported", "reason": f"imported from {source}"},
        "imported_from": origin,
    }
    if best is not None:
        best.job_id = job.id
    session.flush()
    return policy
