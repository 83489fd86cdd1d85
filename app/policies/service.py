"""Who may read a policy or start a run from it: its owner, and anyone for a published one;
publishing and withdrawing (see docs/decisions.md, "Weights stay with their owner"); and the
registry's names and tags: their rules, renaming and tagging (only the owner or an admin)."""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import datetime
from typing import Protocol

from sqlalchemy import ColumnElement, or_, select, true
from sqlalchemy.orm import Session

from app.artifacts.service import ArtifactKind
from app.db import by_id, is_id, utcnow
from app.models import (
    Artifact,
    Job,
    PolicyRecord,
    PolicyTag,
)
from app.settings import get_settings
from app.ttl import TtlCache


class Viewer(Protocol):
    """Who asks (app.auth.service.Principal): all the service needs to know is whether they own a job."""

    def owns(self, owner: str | None) -> bool: ...


class Lister(Viewer, Protocol):
    """A viewer who lists: the listing's SQL needs whose jobs they own, not only a yes or no."""

    @property
    def owner(self) -> str | None:
        """The owner of the jobs this viewer owns; None: every job's (an admin)."""
        ...


def find_policy_for(session: Session, viewer: Viewer, policy_id: str) -> PolicyRecord | None:
    """A policy is its job's: visible to whoever may see the job, or to every key once published
    (may_start_from), and as absent as a missing one to anyone else."""
    policy = by_id(session, PolicyRecord, policy_id)
    if policy is None:
        return None
    # Its job's owner alone: the job's row is wide, and the routes that ask only need this.
    owner = session.scalar(select(Job.owner).where(Job.id == policy.job_id))
    return policy if may_start_from(policy, owner, viewer.owns) else None


@dataclass(frozen=True)
class Serving:
    """What answering `act` needs of a policy, and who may see it."""

    id: str
    observation: int
    onnx_id: str | None  # its newest ONNX file; None: not exported (yet, or it cannot be)
    owner: str | None  # its job's
    published_at: datetime | None


# Policies served lately, believed for COGRL_POLICY_CACHE_S: a controller's steps ask for the
# same policy hundreds of times a second. Only exported ones are kept (a new export is seen when
# it lands); publishing or withdrawing one in this process is seen at once, elsewhere within the
# window (docs/decisions.md, "A verified key is kept for two seconds").
SERVING: TtlCache[str, Serving] = TtlCache()


def find_serving_for(session: Session, viewer: Viewer, policy_id: str) -> Serving | None:
    """find_policy_for's answer for `act`, in one statement: the policy's columns that serving
    reads, its job's owner and its newest ONNX file's id, without building the ORM objects."""
    if not is_id(policy_id):
        return None
    served = SERVING.get(policy_id, get_settings().policy_cache_s)
    if served is None:
        served = _serving(session, policy_id)
        if served is not None and served.onnx_id is not None:
            SERVING.put(policy_id, served)
    if served is None or not _visible(served.published_at, served.owner, viewer.owns):
        return None
    return served


def _serving(session: Session, policy_id: str) -> Serving | None:
    newest_onnx = (
        select(Artifact.id)
        .where(Artifact.run_id == PolicyRecord.run_id, Artifact.kind == ArtifactKind.ONNX)
        .order_by(Artifact.created_at.desc())
        .limit(1)
        .scalar_subquery()
    )
    row = session.execute(
        select(
            PolicyRecord.id,
            PolicyRecord.observation,
            newest_onnx,
            Job.owner,
            PolicyRecord.published_at,
        )
        .join(Job, Job.id == PolicyRecord.job_id, isouter=True)
        .where(PolicyRecord.id == policy_id)
    ).one_or_none()
    return None if row is None else Serving(*row)


def _visible(published_at: datetime | None, owner: str | None, owns: Owns | None) -> bool:
    """may_start_from's rule on the two columns it reads."""
    return owns is None or published_at is not None or owns(owner)


# Whether the asker owns a job of this owner (app.auth.service.Principal.owns: an admin owns every one).
Owns = Callable[[str | None], bool]
# The service's own jobs: their policies are the shared library when their start was (born_published).
SERVICE_PURPOSES = ("seed", "self_learning")


def may_start_from(policy: PolicyRecord, owner: str | None, owns: Owns | None) -> bool:
    """The rule of "Weights stay with their owner": a key starts only from its own jobs' policies and published ones. `owner`:
    the policy's job's; `owns` None is the service, which reads every policy and whose own
    policies are published only when their start was (born_published), so none of them carries
    private weights to other keys."""
    return _visible(policy.published_at, owner, owns)


def visible(viewer: Lister) -> ColumnElement[bool]:
    """may_start_from as a WHERE clause over the policies table, for listings: a policy is listed to
    exactly those to whom find_policy_for answers it (tests/test_policy_registry.py holds the two
    to each other): published ones, and those of jobs the viewer owns; everything to an admin."""
    if viewer.owner is None:
        return true()
    return or_(
        PolicyRecord.published_at.is_not(None),
        PolicyRecord.job_id.in_(select(Job.id).where(Job.owner == viewer.owner)),
    )


def owners_of(session: Session, policies: Iterable[PolicyRecord]) -> dict[str, str | None]:
    """The owner of each policy's job, by job id: one query."""
    ids = {p.job_id for p in policies}
    if not ids:
        return {}
    rows = session.execute(select(Job.id, Job.owner).where(Job.id.in_(ids)))
    return {job_id: owner for job_id, owner in rows}


def born_published(session: Session, job: Job) -> bool:
    """Whether a policy this job makes is published at birth: the service's own work (seeding,
    self-learning; no owner) is the shared library, unless it started from weights that are not
    (a self-learning re-test from a private incumbent's start), or from a policy deleted since,
    whose lineage can no longer be told."""
    if job.owner is not None or job.purpose not in SERVICE_PURPOSES:
        return False
    if job.warm_start_policy_id is None:
        return not (job.selection or {}).get("warm_start")
    start = session.get(PolicyRecord, job.warm_start_policy_id)
    return start is not None and start.published_at is not None


def publish(policy: PolicyRecord, actor: str) -> PolicyRecord:
    """Share a policy with every key (an admin's act; publishing again keeps the first stamp)."""
    if policy.published_at is None:
        policy.published_at, policy.published_by = utcnow(), actor
    SERVING.forget(lambda served: served.id == policy.id)
    return policy


def withdraw(policy: PolicyRecord) -> PolicyRecord:
    """Make a policy its owner's again. New starts from it stop; copies made while it was
    published (downloads, policies derived from it) are not called back."""
    policy.published_at = policy.published_by = None
    SERVING.forget(lambda served: served.id == policy.id)
    return policy


# --- the registry: names and tags --------------------------------------------------------------

NAME_MAX, TAG_MAX, TAGS_MAX = 64, 32, 16
WORD_PATTERN = r"^[a-z0-9][a-z0-9._-]*$"
_WORD = re.compile(WORD_PATTERN)
WORD_RULE = "lowercase letters, digits, '.', '_' and '-', starting with a letter or a digit"


def word_problem(value: str, limit: int) -> str | None:
    """What is wrong with a name or a tag, or None: 1 to `limit` characters of WORD_RULE."""
    if not 1 <= len(value) <= limit:
        return f"must be 1 to {limit} characters, got {len(value)}"
    if not _WORD.fullmatch(value):
        return f"must be {WORD_RULE}, got {value[:80]!r}"
    return None


def name_problem(name: str) -> str | None:
    return word_problem(name, NAME_MAX)


def tag_problem(tag: str) -> str | None:
    return word_problem(tag, TAG_MAX)


def may_change(owner: str | None, viewer: Viewer) -> bool:
    """Whether the viewer may rename or tag the policy: its owner and admins may; a key that sees
    it because it is published may not."""
    return viewer.owns(owner)


def rename(policy: PolicyRecord, name: str) -> PolicyRecord:
    """Give the policy another name (checked by name_problem); at the flush it takes the next
    version under that name (app.models). The same name again changes nothing."""
    if name != policy.name:
        policy.name = name
    return policy


def set_tags(policy: PolicyRecord, tags: Iterable[str]) -> PolicyRecord:
    """Make the policy's tags these (a set: repeats fold, the order is alphabetical)."""
    held = {row.tag: row for row in policy.tag_rows}
    policy.tag_rows = [held.get(t) or PolicyTag(tag=t) for t in sorted(set(tags))]
    return policy
