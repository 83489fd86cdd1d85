"""Proposals for a case a self-learning cycle revisits: other (a, lambda) worth training.

Six sources; the first two come first, the rest are interleaved so that a small budget still tries
each kind:
- retest: the incumbent itself while it rests on few restarts (a lucky incumbent gets caught);
- intensify: the challenger whose pooled mean beats the incumbent's but whose lower bound has not
  cleared it yet, again, so that its new restarts pool with its old ones and decide (SMAC's and
  irace's intensification: a promising challenger earns more runs instead of being forgotten);
- neighbour: the incumbents of the nearest other cases (what worked on similar problems);
- transfer (the other warm start; the value predates the name): the incumbent configuration fine-tuned from the nearest compatible case's policy, or,
  when the incumbent was itself fine-tuned, trained from random weights (each is judged on its
  own evidence, so a warm start that hurts loses);
- algorithm: the registry's defaults of every other algorithm type;
- tpe: Optuna's TPE sampler over the incumbent algorithm's space, seeded with every result the
  case has ever had (ask-and-tell: past results are added as finished trials, then asked).
Configurations the case has already been trained with at this budget are not proposed again,
except by the re-test and intensification.
"""

from __future__ import annotations

import hashlib
import warnings
from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from app.library import warm_start as warm_starts
from app.library.configuration import Configuration, is_warm
from app.library.control import lenders, within_radius
from app.library.features import extract
from app.library.importance import distributions, importances
from app.library.schemas import WarmStart
from app.library.scoring import Score, beats
from app.library.service import evidence, history, incumbent_key, result_key
from app.models import Case, CaseResult, PolicyRecord
from app.scenarios.service import load
from learn import registry

# An incumbent resting on fewer restarts than this is re-tested first.
RETEST_BELOW = 4
# TPE samples from its prior until a case has this many past results of the algorithm.
TPE_STARTUP = 2
# A promising challenger is run again until its pooled evidence has this many restarts; past that,
# a mean above the incumbent's that still cannot clear it is a difference too small to matter.
INTENSIFY_UP_TO = 8


@dataclass(frozen=True)
class Proposal:
    source: str  # retest|intensify|neighbour|transfer|algorithm|tpe
    algorithm: str
    hyperparameters: dict[str, Any]
    why: str
    warm_start: WarmStart | None = None


def with_fixed(
    algorithm: str, hyperparameters: dict[str, Any], fixed: dict[str, Any]
) -> dict[str, Any]:
    """The full hyperparameters with the cycle's fixed ones applied where the algorithm has them."""
    known = registry.get(algorithm).params.model_fields
    return registry.parse(
        algorithm, {**hyperparameters, **{k: v for k, v in fixed.items() if k in known}}
    ).model_dump()


def propose(
    session: Session,
    case: Case,
    *,
    count: int,
    budget_env_steps: int,
    fixed: dict[str, Any],
    seed: int,
    tpe_top: int | None = None,
) -> list[Proposal]:
    """Up to `count` proposals for the case, in the order they should be tried. `tpe_top`: TPE
    searches only that many hyperparameters, the most important by the library's history."""
    past = history(session, case.id)
    seen = {result_key(r) for r in past}
    out: list[Proposal] = []

    def add(p: Proposal) -> bool:
        key = Configuration.of(p, budget_env_steps, p.warm_start is not None).key()
        if len(out) >= count or (key in seen and p.source not in ("retest", "intensify")):
            return False
        seen.add(key)
        out.append(p)
        return True

    incumbent_start = _incumbent_warm_start(session, case, past)
    if case.restarts < RETEST_BELOW and case.algorithm in registry.ALGORITHMS:
        add(
            Proposal(
                "retest",
                case.algorithm,
                dict(case.hyperparameters),
                f"the incumbent rests on {case.restarts} restart(s) (< {RETEST_BELOW}): re-test it",
                incumbent_start,
            )
        )
    promising = _promising(session, case, past, budget_env_steps)
    if promising is not None:
        add(promising)
    streams = [
        _neighbours(session, case, fixed),
        _other_start(session, case, incumbent_start, fixed),
        _tpe(case, past, fixed, seed, _narrowed(session, case.algorithm, tpe_top)),
        _algorithms(case, fixed),
    ]
    while len(out) < count and streams:
        for stream in list(streams):
            # Each stream gives its next proposal that is new to the case; an exhausted one drops out.
            while True:
                p = next(stream, None)
                if p is None:
                    streams.remove(stream)
                    break
                if add(p):
                    break
            if len(out) >= count:
                break
    return out


def _neighbours(session: Session, case: Case, fixed: dict[str, Any]):
    near = within_radius(
        session, extract(load(case.spec)), list(registry.ALGORITHMS), exclude=[case.id]
    )
    for other, distance in near:
        yield Proposal(
            "neighbour",
            other.algorithm,
            with_fixed(other.algorithm, other.hyperparameters, fixed),
            f"incumbent of neighbour case {other.id} at distance {distance:.3f} "
            f"(lower bound {other.score_lower:.3f})",
        )


def _same_start(session: Session, result: CaseResult, why: str) -> WarmStart | None:
    """The policy a result's runs started from, if any and if it still exists."""
    if not is_warm(result.provenance):
        return None
    was = result.provenance["warm_start"]
    policy = session.get(PolicyRecord, was["policy_id"])
    if policy is None:
        return None
    return warm_starts.warm_start_of(policy, "self_learning", f"{why}: {was['why']}")


def _incumbent_warm_start(session: Session, case: Case, past: list[CaseResult]) -> WarmStart | None:
    """A re-test starts where the incumbent did: from the same policy, if it started from one."""
    best = next((r for r in past if r.id == case.best_result_id), None)
    return None if best is None else _same_start(session, best, "the incumbent's own start")


def _promising(
    session: Session, case: Case, past: list[CaseResult], budget_env_steps: int
) -> Proposal | None:
    """The challenger with the highest pooled mean above the incumbent's that has not cleared it
    (fewer than INTENSIFY_UP_TO restarts), at this budget, started as it was before."""
    inc = incumbent_key(session, case)
    found = [
        e
        for key, e in evidence(past).items()
        if key != inc
        and e.latest.budget_env_steps == budget_env_steps
        and e.latest.algorithm in registry.ALGORITHMS
        and case.score < e.score.mean
        and e.score.restarts < INTENSIFY_UP_TO
        and not beats(e.score, Score(case.score, case.score_std, case.restarts))[0]
    ]
    if not found:
        return None
    e = max(found, key=lambda e: e.score.mean)
    r = e.latest
    start = _same_start(session, r, f"as result {r.id} started")
    if is_warm(r.provenance) and start is None:
        return None  # its policy is gone: the same configuration cannot be run again
    return Proposal(
        "intensify",
        r.algorithm,
        dict(r.hyperparameters),
        f"result {r.id}'s configuration again: its mean {e.score.mean:.4f} over "
        f"{e.score.restarts} restart(s) is above the incumbent's {case.score:.4f} but its lower "
        f"bound {e.score.lower:.4f} is not; more restarts pool with these and decide",
        start,
    )


def _other_start(
    session: Session, case: Case, incumbent_start: WarmStart | None, fixed: dict[str, Any]
):
    """The incumbent's configuration with the other start: fine-tuned from the nearest compatible
    neighbour's policy if it was trained from random weights, and the other way round."""
    if (
        case.algorithm not in registry.ALGORITHMS
        or not registry.get(case.algorithm).capabilities.warm_start
    ):
        return
    hp = with_fixed(case.algorithm, case.hyperparameters, fixed)
    if incumbent_start is not None:
        yield Proposal(
            "transfer",
            case.algorithm,
            hp,
            "the incumbent was fine-tuned from a policy: train its configuration from random weights",
        )
        return
    near = lenders(session, extract(load(case.spec)), [case.algorithm], exclude=[case.id])
    warm, _ = warm_starts.nearest_policy(session, near, case.algorithm, hp, "self_learning")
    if warm is not None:
        yield Proposal(
            "transfer",
            case.algorithm,
            hp,
            f"the incumbent's configuration fine-tuned from {warm.why}",
            warm,
        )


def _algorithms(case: Case, fixed: dict[str, Any]):
    for name, entry in registry.ALGORITHMS.items():
        if name != case.algorithm:
            yield Proposal(
                "algorithm",
                name,
                with_fixed(name, entry.defaults(), fixed),
                f"another algorithm type: {entry.title} with its registry defaults",
            )


def tpe_study(
    algorithm: str,
    past: list[CaseResult],
    fixed: dict[str, Any],
    seed: int,
    only: list[str] | None = None,
) -> tuple[Any, dict[str, Any], int]:
    """A TPE study over the algorithm's space (or the `only` part of it) with every past result of
    it told as a finished trial."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    dists = distributions(algorithm, fixed)
    if only is not None:
        dists = {k: dists[k] for k in only if k in dists}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optuna's experimental-feature warnings
        study = optuna.create_study(
            direction="maximize",
            sampler=optuna.samplers.TPESampler(n_startup_trials=TPE_STARTUP, seed=seed),
        )
    told = 0
    for r in past:
        if r.algorithm != algorithm:
            continue
        params = {k: r.hyperparameters[k] for k in dists if k in r.hyperparameters}
        try:
            study.add_trial(
                optuna.trial.create_trial(
                    params=params, distributions={k: dists[k] for k in params}, value=r.score
                )
            )
            told += 1
        except (
            ValueError
        ):  # a value outside today's space (the registry narrowed since): not evidence here
            continue
    return study, dists, told


def _narrowed(session: Session, algorithm: str, top: int | None) -> list[str] | None:
    """The `top` most important hyperparameters of the algorithm by the library's history, or
    None (search them all) when not asked or not yet known."""
    if top is None or algorithm not in registry.ALGORITHMS:
        return None
    ranked = importances(session, algorithm)["importances"]
    return list(ranked)[:top] if ranked else None


def _tpe(
    case: Case,
    past: list[CaseResult],
    fixed: dict[str, Any],
    seed: int,
    only: list[str] | None = None,
):
    if case.algorithm not in registry.ALGORITHMS:
        return
    study, dists, told = tpe_study(case.algorithm, past, fixed, seed, only)
    how = (
        f"TPE seeded with {told} past result(s)"
        if told >= TPE_STARTUP
        else f"TPE prior sample ({told} past result(s))"
    )
    if only is not None:
        how += f" over the {len(dists)} most important hyperparameters ({', '.join(dists)})"
    for _ in range(8):  # enough asks to find a configuration new to the case
        trial = study.ask(fixed_distributions=dists)
        base = {k: v for k, v in case.hyperparameters.items() if k not in dists}
        yield Proposal(
            "tpe",
            case.algorithm,
            with_fixed(case.algorithm, {**base, **trial.params}, fixed),
            f"{how} of {case.algorithm} on this case",
        )


def seed_for(*parts: str) -> int:
    return int.from_bytes(hashlib.sha256(":".join(parts).encode()).digest()[:4], "big") % 2**31
