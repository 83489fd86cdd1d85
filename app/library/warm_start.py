"""Warm starts between cases: a case's best policy as the starting point of its neighbours.

crl_cbam's and TRANSFER's networks do not depend on the team size or the map, so the weights that
solved one case can start the training of a similar one. This module says which policy
(the incumbent policy of the nearest compatible case of the same task within the warm-start
radius, `control.lenders`), whether a policy
fits a configuration (same algorithm, same network: `registry.architecture`), whose policies a
key may start from (its own and published ones: `may_start_from`), and keeps the rule
that a warm start which hurt a case is not proposed from it again. Torch-free: compatibility is read
from the registry, and the worker loads the weights (`learn.training.train(init=...)`).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable
from typing import Any

from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session, selectinload

from app.db import by_id
from app.errors import InvalidField
from app.library.configuration import is_warm
from app.library.schemas import WarmStart
from app.library.scoring import Score
from app.library.service import result_score
from app.models import Case, CaseResult, Job, PolicyRecord
from app.policies.service import Owns, may_start_from, owners_of
from learn import registry
from sim.observation import version_mismatch


def incompatibility(
    policy: PolicyRecord, algorithm: str, hyperparameters: dict[str, Any]
) -> str | None:
    """Why the policy cannot start a run of (algorithm, hyperparameters); None when it can."""
    entry = registry.ALGORITHMS.get(algorithm)
    if entry is None or not entry.capabilities.warm_start:
        return f"{algorithm}'s networks are sized for one team; it cannot start from a policy"
    if policy.algorithm != algorithm:
        return f"policy {policy.id} is a {policy.algorithm} policy; the job trains {algorithm}"
    stale = version_mismatch(policy.observation)
    if stale is not None:
        return f"policy {policy.id}: {stale}"
    differ = [
        f"{k} ({policy.hyperparameters.get(k)!r} there, {hyperparameters.get(k)!r} here)"
        for k in entry.architecture
        if policy.hyperparameters.get(k) != hyperparameters.get(k)
    ]
    if differ:
        return f"policy {policy.id}'s network differs in " + ", ".join(differ)
    return None


# Built once: every "auto" selection runs it.
_INCUMBENT_RESULTS = (
    select(Case.id, Job.result)
    .join(CaseResult, Case.best_result_id == CaseResult.id)
    .join(Job, CaseResult.job_id == Job.id)
    .where(Case.id.in_(bindparam("ids", expanding=True)))
)


def case_policies(session: Session, case_ids: Collection[str]) -> dict[str, PolicyRecord]:
    """The policy behind each case's incumbent (the best restart of the job that filed its best
    result), for the cases that have one: two queries whatever the number of cases."""
    if not case_ids:
        return {}
    rows = session.execute(_INCUMBENT_RESULTS, {"ids": list(case_ids)}).all()
    wanted = {cid: (res or {}).get("policy_id") for cid, res in rows}
    if not any(wanted.values()):
        return {}
    found = {
        p.id: p
        for p in session.scalars(
            select(PolicyRecord)
            .where(PolicyRecord.id.in_([p for p in wanted.values() if p]))
            .options(selectinload(PolicyRecord.tag_rows))
        )
    }
    return {cid: found[pid] for cid, pid in wanted.items() if pid in found}


def case_of_policy(session: Session, policy: PolicyRecord) -> Case | None:
    """The case whose incumbent this policy is, if any (the warm start's provenance)."""
    cases = session.scalars(
        select(Case)
        .join(CaseResult, Case.best_result_id == CaseResult.id)
        .where(CaseResult.job_id == policy.job_id, Case.status == "active")
    ).all()
    theirs = case_policies(session, [c.id for c in cases])
    return next((c for c in cases if c.id in theirs and theirs[c.id].id == policy.id), None)


def warm_start_of(
    policy: PolicyRecord, source: str, why: str, case: Case | None = None
) -> WarmStart:
    return WarmStart(
        policy_id=policy.id,
        source=source,
        case_id=case.id if case is not None else None,
        job_id=policy.job_id,
        spec_id=policy.spec_id,
        algorithm=policy.algorithm,
        why=why,
    )


def hurt_here(
    session: Session, case: Case, algorithm: str, hyperparameters: dict[str, Any]
) -> str | None:
    """Why a warm start is not proposed on the strength of this case: its history holds both warm and
    cold results of the configuration, and the cold ones' lower bound is the higher."""
    pooled: dict[bool, Score] = {}
    for r in session.scalars(
        select(CaseResult).where(CaseResult.case_id == case.id, CaseResult.algorithm == algorithm)
    ):
        if r.hyperparameters != hyperparameters:
            continue
        s = result_score(r)
        warm = is_warm(r.provenance)
        pooled[warm] = pooled[warm].pooled(s) if warm in pooled else s
    if True in pooled and False in pooled and pooled[False].lower > pooled[True].lower:
        return (
            f"on case {case.id} this configuration scored better from scratch (lower bound "
            f"{pooled[False].lower:.3f}) than fine-tuned (lower bound {pooled[True].lower:.3f})"
        )
    return None


def nearest_policy(
    session: Session,
    cases: Iterable[tuple[Case, float]],
    algorithm: str,
    hyperparameters: dict[str, Any],
    source: str,
    owns: Owns | None = None,
) -> tuple[WarmStart | None, str]:
    """The incumbent policy of the nearest case that fits and that the asker may start from
    (cases in order of distance), or None and why not. A case whose policy is another key's and
    unpublished is passed over for the next, and the answer says so."""
    skipped: list[str] = []
    private: list[str] = []
    cases = list(cases)
    policies = case_policies(session, [c.id for c, _ in cases])
    # Whose they are matters only for the unpublished ones, and only when a key asks.
    unpublished = [p for p in policies.values() if p.published_at is None]
    owner = owners_of(session, unpublished) if owns is not None else {}
    for case, distance in cases:
        policy = policies.get(case.id)
        if policy is None:
            continue
        if not may_start_from(policy, owner.get(policy.job_id), owns):
            private.append(case.id)
            continue
        why_not = incompatibility(policy, algorithm, hyperparameters)
        if why_not is not None:
            skipped.append(f"case {case.id}: {why_not}")
            continue
        score = (case.metrics.get("success_rate") or {}).get("mean")
        rate = f", {score:.0f} % success" if isinstance(score, int | float) else ""
        passed = f"; {_passed_over(private)}" if private else ""
        return (
            warm_start_of(
                policy,
                source,
                f"the incumbent policy of case {case.id} at distance {distance:.3f}{rate}{passed}",
                case,
            ),
            "",
        )
    if skipped:
        return None, "no compatible policy among the neighbours (" + "; ".join(
            skipped[:3] + ([_passed_over(private)] if private else [])
        ) + ")"
    if private:
        return None, (
            "no case of the same task within the warm-start radius has a policy this key may "
            f"start from ({_passed_over(private)}), so from random weights"
        )
    return None, "no case of the same task within the warm-start radius has a stored policy"


def _passed_over(case_ids: list[str]) -> str:
    shown = ", ".join(case_ids[:3]) + (
        f" and {len(case_ids) - 3} more" if len(case_ids) > 3 else ""
    )
    return f"passed over case(s) {shown}: their policies are other keys' and not published"


def user_policy(
    session: Session,
    policy_id: str,
    algorithm: str,
    hyperparameters: dict[str, Any],
    owns: Owns | None,
) -> WarmStart:
    """The policy a user named, if they may start from it (may_start_from) and it fits;
    InvalidField naming `warm_start.policy` if not. Another key's unpublished policy is refused
    in the words of one that does not exist, as its downloads are 404s: no key can tell the two
    apart."""
    field = ("warm_start", "policy")
    policy = by_id(session, PolicyRecord, policy_id)
    job = session.get(Job, policy.job_id) if policy is not None else None
    if policy is None or job is None or not may_start_from(policy, job.owner, owns):
        raise InvalidField(field, f"no policy {policy_id[:64]!r} that this key may start from")
    why_not = incompatibility(policy, algorithm, hyperparameters)
    if why_not is not None:
        raise InvalidField(field, why_not)
    case = case_of_policy(session, policy)
    return warm_start_of(policy, "user", f"the user asked to start from policy {policy.id}", case)
