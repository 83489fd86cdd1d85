"""Cognitive control: match the features of a new problem to the case library and pick
(a*, lambda*) with its provenance, or fall back to the registry's defaults and say so.

The nearest cases (app.library.matcher) within COGRL_MATCH_RADIUS are the neighbours; the one
whose incumbent has the best lower bound wins (evidence counts, not only the mean), ties going
to the nearer. The neighbours' distinct configurations, best first, then the registry's defaults,
form the portfolio: the job runs its first entry, self-learning cycles try the others. A user's
explicit algorithm or hyperparameters override the choice and are recorded as such.
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from sqlalchemy.orm import Session

from app.errors import InvalidField, from_pydantic
from app.library import budgets, matcher
from app.library import queries as library_queries
from app.library import warm_start as warm_starts
from app.library.configuration import Ask
from app.library.features import FEATURE_VERSION, extract
from app.library.schemas import (
    Neighbour,
    PortfolioEntry,
    Selection,
    TargetOut,
    WarmStartPolicy,
)
from app.models import Case
from app.policies import service as policy_access
from app.settings import get_settings
from learn import registry
from sim.spec import ScenarioSpec, SpecError, other_team

# The paper's method leads the default portfolio.
DEFAULT_ALGORITHM = "crl_cbam"
NEIGHBOURS = 5
# Restarts behind an incumbent at which its evidence counts fully towards the confidence.
CONFIDENT_RESTARTS = 3


def parse_choice(algorithm: str, hyperparameters: dict[str, Any] | None) -> dict[str, Any]:
    """The full hyperparameters of `algorithm`, defaults filled in; InvalidField naming the field if not valid."""
    if algorithm not in registry.ALGORITHMS:
        names = ", ".join(["auto", *registry.ALGORITHMS])
        raise InvalidField(("algorithm",), f"unknown algorithm {algorithm!r}; one of {names}")
    try:
        return registry.parse(algorithm, hyperparameters).model_dump()
    except ValidationError as exc:
        raise from_pydantic(exc, ("hyperparameters",)) from exc


def known_hyperparameters() -> set[str]:
    """Every hyperparameter name some registered algorithm has (registered at import, so read per call)."""
    return set().union(*(e.params.model_fields for e in registry.ALGORITHMS.values()))


def compatible_algorithms(hyperparameters: dict[str, Any] | None) -> list[str]:
    """Algorithms that have every hyperparameter the user set, the paper's method first."""
    keys = set(hyperparameters or {})
    names = [a for a, e in registry.ALGORITHMS.items() if keys <= set(e.params.model_fields)]
    if not names:
        unknown = sorted(keys - known_hyperparameters()) or sorted(keys)
        raise InvalidField(
            ("hyperparameters", unknown[0]),
            "no registered algorithm has all of the hyperparameters given: "
            + ", ".join(sorted(keys)),
        )
    return sorted(names, key=lambda a: a != DEFAULT_ALGORITHM)


def default_portfolio(algorithms: list[str]) -> list[PortfolioEntry]:
    return [
        PortfolioEntry(
            algorithm=a,
            hyperparameters=registry.get(a).defaults(),
            source="default",
            why=f"registry defaults of {a}",
        )
        for a in algorithms
    ]


def select_configuration(
    session: Session,
    spec: ScenarioSpec,
    algorithm: str = "auto",
    hyperparameters: dict[str, Any] | None = None,
    warm_start: str | WarmStartPolicy = "auto",
    owns: policy_access.Owns | None = None,
    snap: matcher.Snapshot | None = None,
) -> Selection:
    """Steps 2 and 3 of the online process: extract features, select (a*, lambda*), and the
    policy its runs start from (`warm_start`: auto, never, or the user's policy). `owns` says
    whose jobs the asker owns: a key starts from its own policies and published ones; None is
    the service itself, which may start from any (policy_access.may_start_from). `snap`: the
    library's matrix as the caller read it (None: read now)."""
    selection, near = _select(session, spec, algorithm, hyperparameters, snap)
    _fit_extra_team(spec, selection, hyperparameters)
    return with_warm_start(session, selection, near, warm_start, owns, snap)


def _fit_extra_team(spec: ScenarioSpec, selection: Selection, asked: dict[str, Any] | None) -> None:
    """An extra training team (crl_cbam's `extra_team`) must fit this scenario: the user's is a 422
    naming it; one that came with a case's choice for another scenario is dropped, and said so."""
    n = selection.hyperparameters.get("extra_team") or 0
    if not n:
        return
    try:
        other_team(spec, n, "extra_team")
    except SpecError as exc:
        if asked and "extra_team" in asked:
            raise InvalidField(("hyperparameters", "extra_team"), str(exc)) from exc
        selection.hyperparameters["extra_team"] = 0
        selection.reason += f"; its extra team of {n} does not fit this scenario, so none"


def within_radius(
    session: Session,
    features: dict[str, float],
    algorithms: list[str],
    exclude: list[str] | None = None,
    radius: float | None = None,
    snap: matcher.Snapshot | None = None,
) -> list[tuple[Case, float]]:
    """The nearest cases (of these algorithms) within `radius` (the match radius unless given),
    nearest first, with their distance; in `snap` when given (else the library as it is now)."""
    radius = get_settings().match_radius if radius is None else radius
    found = matcher.nearest(
        snap if snap is not None else matcher.snapshot(session),
        features,
        NEIGHBOURS,
        algorithms=algorithms,
        exclude=exclude or (),
    )
    rows = library_queries.cases_by_id(session, [m.case_id for m in found if m.distance <= radius])
    return [(rows[m.case_id], m.distance) for m in found if m.case_id in rows]


def same_task(
    near: list[tuple[Case, float]], features: dict[str, float]
) -> list[tuple[Case, float]]:
    """The cases of the query's task: a formation policy does not start a containment run, nor
    the reverse (the rewards and the success rule differ; no such warm start was measured)."""
    kind = "containment" if features["containment"] else "formation"
    return [(c, d) for c, d in near if c.spec.kind == kind]


def lenders(
    session: Session,
    features: dict[str, float],
    algorithms: list[str],
    exclude: list[str] | None = None,
    snap: matcher.Snapshot | None = None,
) -> list[tuple[Case, float]]:
    """Where a policy to start from is looked for: the nearest cases of the same task within the
    warm-start radius, which reaches further than the match radius (docs/decisions.md)."""
    near = within_radius(
        session, features, algorithms, exclude, radius=get_settings().warm_start_radius, snap=snap
    )
    return same_task(near, features)


def select_for(
    session: Session,
    spec: ScenarioSpec,
    ask: Ask,
    owns: policy_access.Owns | None = None,
) -> Selection:
    """select_configuration with what a user asks (a job and a recommendation alike), then the
    stop rule and the budget its runs get (app.library.budgets); the library read once for all
    three (its matrix, `snap`)."""
    snap = matcher.snapshot(session)
    selection = select_configuration(
        session, spec, ask.algorithm, ask.hyperparameters, ask.warm_start, owns, snap
    )
    target = budgets.target_for(ask.algorithm, ask.target)
    return with_budget(session, spec, selection, target, ask.cap_env_steps, snap)


def with_budget(
    session: Session,
    spec: ScenarioSpec,
    selection: Selection,
    target: TargetOut | None,
    cap: int | None,
    snap: matcher.Snapshot | None = None,
) -> Selection:
    """The target and the budget of the selection's runs, proposed from the records of the
    nearest cases of the same task (the warm-start radius) or the scenario's size, and every
    reason of the choice gathered in `why`."""
    cases = lenders(session, selection.features, [selection.algorithm], snap=snap)
    selection.target = target
    selection.budget = budgets.propose(
        session,
        spec,
        selection.algorithm,
        selection.warm_start is not None,
        target,
        cases,
        cap,
    )
    selection.why = {
        "algorithm": selection.reason,
        "hyperparameters": (
            f"the user set {', '.join(selection.user_overrides)}; the rest "
            if selection.user_overrides
            else ""
        )
        + (
            "as the chosen case's incumbent"
            if selection.source == "case"
            else f"the registry defaults of {selection.algorithm}"
            if selection.source == "default"
            else "the registry defaults"
        ),
        "warm_start": selection.warm_start.why
        if selection.warm_start is not None
        else (selection.warm_start_note or "none"),
        "target": (
            f"{target.success_rate:g} % on {target.confirm_episodes} fresh validation episodes"
            + (" (the default of 'auto' jobs)" if target.source == "default" else "")
            if target is not None
            else "none: the runs train to the cap"
        ),
        "budget": selection.budget.why,
    }
    return selection


def with_warm_start(
    session: Session,
    selection: Selection,
    near: list[tuple[Case, float]] | None,
    warm_start: str | WarmStartPolicy,
    owns: policy_access.Owns | None,
    snap: matcher.Snapshot | None = None,
) -> Selection:
    """The warm start on top of the choice: the user's policy, none, or (auto) the incumbent
    policy of the nearest case of the same task within the warm-start radius that fits the chosen
    configuration and that `owns` may start from (policy_access.may_start_from), unless the case the
    choice comes from has seen that configuration do better from scratch. `near`: those cases
    (`lenders`), or None when the choice did not search them (a user's algorithm)."""
    algorithm, hp = selection.algorithm, selection.hyperparameters
    if isinstance(warm_start, WarmStartPolicy):
        selection.warm_start_mode = "user"
        selection.warm_start = warm_starts.user_policy(
            session, warm_start.policy, algorithm, hp, owns
        )
    elif warm_start == "never":
        selection.warm_start_mode = "never"
        selection.warm_start_note = "the user asked to train from random weights"
    elif not registry.get(algorithm).capabilities.warm_start:
        selection.warm_start_note = (
            f"{algorithm}'s networks are sized for one team; it cannot start from a policy"
        )
    else:
        if near is None:
            near = lenders(session, selection.features, [algorithm], snap=snap)
        fits = [(c, d) for c, d in near if c.algorithm == algorithm]
        warm, note = warm_starts.nearest_policy(session, fits, algorithm, hp, "case", owns)
        chosen = selection.portfolio[0].case_id if selection.portfolio else None
        origin = next((c for c, _ in near if c.id == chosen), None)
        # Asked only once there is a policy to start from: no query when there is none.
        hurt = warm_starts.hurt_here(session, origin, algorithm, hp) if warm and origin else None
        selection.warm_start = None if hurt else warm
        selection.warm_start_note = hurt or note or None
    if selection.warm_start is not None:
        selection.reason += f"; starts from {selection.warm_start.why}"
    return selection


def _select(
    session: Session,
    spec: ScenarioSpec,
    algorithm: str,
    hyperparameters: dict[str, Any] | None,
    snap: matcher.Snapshot | None = None,
) -> tuple[Selection, list[tuple[Case, float]] | None]:
    """(a*, lambda*) and the cases that may lend a policy (`lenders`: the same task, within the
    warm-start radius), nearest first; None for a user's algorithm: no case is consulted for the
    choice, and the warm start searches only if it needs to."""
    features = extract(spec)
    overrides = sorted((hyperparameters or {}).keys())
    said = f"; the user set {', '.join(overrides)}" if overrides else ""
    if algorithm != "auto":
        hp = parse_choice(algorithm, hyperparameters)
        return Selection(
            algorithm=algorithm,
            hyperparameters=hp,
            source="user",
            confidence=1.0,
            reason=f"the user chose {algorithm}"
            + (f" and set {', '.join(overrides)}" if overrides else ""),
            feature_version=FEATURE_VERSION,
            features=features,
            user_overrides=overrides,
        ), None
    allowed = compatible_algorithms(hyperparameters)
    radius = get_settings().match_radius
    snap = snap if snap is not None else matcher.snapshot(session)
    found = matcher.nearest(snap, features, NEIGHBOURS, algorithms=allowed)
    near = [m for m in found if m.distance <= radius]
    cases = library_queries.cases_by_id(session, [m.case_id for m in found])
    found = [m for m in found if m.case_id in cases]  # a case gone since the matrix was loaded
    if near:
        ranked = sorted(near, key=lambda m: (-cases[m.case_id].score_lower, m.distance, m.case_id))
        best, case = ranked[0], cases[ranked[0].case_id]
        portfolio = _portfolio([cases[m.case_id] for m in ranked], allowed)
        confidence = round(
            max(0.0, 1.0 - best.distance / radius) * min(1.0, case.restarts / CONFIDENT_RESTARTS), 3
        )
        reason = (
            f"best lower bound among {len(near)} case(s) within {radius:.2f}: case {case.id} at distance "
            f"{best.distance:.3f} scored {case.score:.3f} (lower bound {case.score_lower:.3f}, "
            f"{case.restarts} restart(s)) with {case.algorithm}"
        )
        weights = {
            n: round(v, 4)
            for n, v in sorted(best.parts.items(), key=lambda kv: -kv[1])[:4]
            if v > 0
        }
        shown, source = near, "case"
    else:
        portfolio, confidence, weights, shown, source = (
            default_portfolio(allowed),
            0.0,
            {},
            found,
            "default",
        )
        reason = (
            "registry defaults (a portfolio of " + ", ".join(p.algorithm for p in portfolio) + ")"
        )
        reason += (
            f": the nearest case {found[0].case_id} is {found[0].distance:.2f} away, beyond {radius:.2f}"
            if found
            else ": the library has no active case to match"
        )
    if hyperparameters:
        for entry in portfolio:
            entry.hyperparameters = parse_choice(
                entry.algorithm, {**entry.hyperparameters, **hyperparameters}
            )
    warm_radius = get_settings().warm_start_radius
    by_distance = same_task(
        [(cases[m.case_id], m.distance) for m in found if m.distance <= warm_radius], features
    )
    return Selection(
        algorithm=portfolio[0].algorithm,
        hyperparameters=portfolio[0].hyperparameters,
        source=source,
        reason=reason + said,
        confidence=confidence,
        feature_version=FEATURE_VERSION,
        features=features,
        weights=weights,
        user_overrides=overrides,
        portfolio=portfolio,
        match_radius=radius,
        warm_start_radius=warm_radius,
        library_size=len(snap),
        neighbours=[_neighbour(m, cases[m.case_id]) for m in shown],
    ), by_distance


def _portfolio(ranked: list[Case], allowed: list[str]) -> list[PortfolioEntry]:
    """Each neighbour's configuration once, best first (kND), then the defaults of the other algorithms."""
    out: list[PortfolioEntry] = []
    for c in ranked:
        if all((p.algorithm, p.hyperparameters) != (c.algorithm, c.hyperparameters) for p in out):
            out.append(
                PortfolioEntry(
                    algorithm=c.algorithm,
                    hyperparameters=dict(c.hyperparameters),
                    source="case",
                    case_id=c.id,
                    why=f"incumbent of case {c.id} (lower bound {c.score_lower:.3f})",
                )
            )
    chosen = {p.algorithm for p in out}
    return out + [p for p in default_portfolio(allowed) if p.algorithm not in chosen]


def _neighbour(m: matcher.Match, c: Case) -> Neighbour:
    return Neighbour(
        case_id=c.id,
        distance=round(m.distance, 4),
        algorithm=c.algorithm,
        hyperparameters=c.hyperparameters,
        score=c.score,
        score_lower=c.score_lower,
        restarts=c.restarts,
        success_rate=(c.metrics.get("success_rate") or {}).get("mean"),
        features=c.features,
    )
