"""The library between deployments: export and import as JSON lines (`cogrl-library/1`).

The export is a header line, then one line per case with its spec, the case, every result that
competed for it and its audit trail. Import deduplicates by the spec's canonical hash (a case that
exists here is left alone), marks new cases origin 'imported', re-extracts features at this
deployment's version, and keeps the results' history with where they came from.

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
import json
from collections.abc import Iterable, Iterator
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.artifacts.service import ArtifactCorrupt, ArtifactKind, artifact_bytes, save_artifact
from app.artifacts.store import ObjectMissing
from app.db import utcnow
from app.library import warm_start as warm_starts
from app.library.curation import events
from app.library.exchange_records import (
    CaseLine,
    LibraryFileError,
    PolicyFileRecord,
    checked_line,
)
from app.library.features import FEATURE_VERSION, extract
from app.library.scoring import Score
from app.library.service import bump, history
from app.models import (
    Artifact,
    Case,
    CaseEvent,
    CaseResult,
    Job,
    JobStatus,
    PolicyRecord,
    Run,
    RunStatus,
    new_id,
)
from app.policies import service as policy_access
from app.scenarios import service as specs
from sim.spec import ScenarioSpec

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


def _iso(value: datetime | None) -> str | None:
    return value.isoformat() if value else None


class ExportError(ValueError):
    """A row this deployment cannot export as it is; the message names it."""


def _policy_member(session: Session, policy: PolicyRecord) -> dict[str, Any]:
    """A case line's `policy`: the policy and its file, read alone (not kept in the session, so an
    export holds one file at a time)."""
    art = session.get(Artifact, policy.artifact_id)
    if art is None:  # its artifact_id is a foreign key: only a concurrent delete gets here
        raise ExportError(f"policy {policy.id} ({policy.name} v{policy.version}): no file")
    try:
        content = artifact_bytes(art)  # checked against the sha256 it was written with
    except (ArtifactCorrupt, ObjectMissing) as exc:
        raise ExportError(
            f"policy {policy.id} ({policy.name} v{policy.version}): {exc}; not exported"
        ) from exc
    finally:
        session.expunge(art)  # one file at a time in memory, whatever the library's size
    digest = art.sha256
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
    checked: list[tuple[ScenarioSpec, CaseLine]] = []
    for number, line in it:
        if not line.strip():
            continue
        try:
            checked.append(checked_line(line))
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
    rec: CaseLine,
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
    session: Session, case: Case, best: CaseResult | None, p: PolicyFileRecord, *, source: str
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
    )
    policy_access.set_tags(policy, p.tags)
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
