"""Cognitive control: match the features of a new problem to the case library and pick
(a*, lambda*) with its provenance, or fall back to the registry's defaults and say so.

Distance follows auto-sklearn's meta-learning warm start (kND): min-max scale each feature over
the library plus the query, then a weighted L1 distance, here averaged so it lies in [0, 1].
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import registry
from app.cognition.features import FEATURE_VERSION, FEATURES, extract
from app.errors import field_error, from_pydantic
from app.models import Case
from app.schemas import Neighbour, Selection
from app.settings import get_settings
from sim.spec import ScenarioSpec

# The portfolio used when no case is near: the paper's method first.
DEFAULT_ALGORITHM = "crl_cbam"
NEIGHBOURS = 5
# Task type and team structure matter more than map details.
WEIGHTS: dict[str, float] = {name: 1.0 for name in FEATURES} | {"containment": 4.0, "n_agents": 2.0, "k": 2.0}


def parse_choice(algorithm: str, hyperparameters: dict[str, Any] | None) -> dict[str, Any]:
    """The full hyperparameters of `algorithm`, defaults filled in; a 422 naming the field if not valid."""
    if algorithm not in registry.ALGORITHMS:
        names = ", ".join(["auto", *registry.ALGORITHMS])
        raise field_error(("body", "algorithm"), f"unknown algorithm {algorithm!r}; one of {names}")
    try:
        return registry.parse(algorithm, hyperparameters).model_dump()
    except ValidationError as exc:
        raise from_pydantic(exc, ("body", "hyperparameters")) from exc


def distances(query: dict[str, float], library: list[dict[str, float]]) -> tuple[list[float], list[dict[str, float]]]:
    """Scaled weighted L1 distance of each library entry to the query, with per-feature parts."""
    names = list(FEATURES)
    lo = {n: min([query[n]] + [f[n] for f in library]) for n in names}
    hi = {n: max([query[n]] + [f[n] for f in library]) for n in names}
    total_w = sum(WEIGHTS[n] for n in names)
    out, parts = [], []
    for f in library:
        part = {}
        for n in names:
            span = hi[n] - lo[n]
            part[n] = WEIGHTS[n] * (abs(f[n] - query[n]) / span if span > 0 else 0.0) / total_w
        out.append(sum(part.values()))
        parts.append(part)
    return out, parts


def select_configuration(
    session: Session,
    spec: ScenarioSpec,
    algorithm: str = "auto",
    hyperparameters: dict[str, Any] | None = None,
) -> Selection:
    """Steps 2 and 3 of the online process: extract features, select (a*, lambda*)."""
    features = extract(spec)
    overrides = sorted((hyperparameters or {}).keys())
    if algorithm != "auto":
        hp = parse_choice(algorithm, hyperparameters)
        return Selection(
            algorithm=algorithm, hyperparameters=hp, source="user", confidence=1.0,
            reason=f"the user chose {algorithm}" + (f" and set {', '.join(overrides)}" if overrides else ""),
            feature_version=FEATURE_VERSION, features=features, user_overrides=overrides,
        )
    cases = session.scalars(
        select(Case).where(Case.status == "active", Case.feature_version == FEATURE_VERSION)
    ).all()
    radius = get_settings().match_radius
    neighbours: list[tuple[float, Case, dict[str, float]]] = []
    if cases:
        dist, parts = distances(features, [c.features for c in cases])
        ranked = sorted(zip(dist, cases, parts), key=lambda t: t[0])
        neighbours = [t for t in ranked[:NEIGHBOURS] if t[0] <= radius]
    if not neighbours:
        near = f"; the nearest case is {min(dist):.2f} away, beyond {radius:.2f}" if cases else "; the library is empty"
        chosen, hp, source = DEFAULT_ALGORITHM, registry.get(DEFAULT_ALGORITHM).defaults(), "default"
        reason, confidence, weights, shown = "registry defaults" + near, 0.0, {}, []
    else:
        # The best outcome among the near cases wins; its lower bound, so evidence counts.
        best_d, best, best_parts = max(neighbours, key=lambda t: (t[1].score - t[1].score_std, -t[0]))
        chosen, hp, source = best.algorithm, dict(best.hyperparameters), "case"
        closeness = 1.0 - best_d / radius
        confidence = round(max(0.0, closeness) * min(1.0, best.restarts / 3.0), 3)
        reason = (
            f"best outcome among {len(neighbours)} case(s) within {radius:.2f}: case {best.id} at "
            f"distance {best_d:.3f} scored {best.score:.3f} with {best.algorithm}"
        )
        weights = dict(sorted(best_parts.items(), key=lambda kv: -kv[1])[:4])
        shown = neighbours
    if hyperparameters:
        hp = parse_choice(chosen, {**hp, **hyperparameters})
        reason += f"; the user set {', '.join(overrides)}"
    return Selection(
        algorithm=chosen, hyperparameters=hp, source=source, reason=reason, confidence=confidence,
        feature_version=FEATURE_VERSION, features=features, weights=weights, user_overrides=overrides,
        neighbours=[
            Neighbour(case_id=c.id, distance=round(d, 4), algorithm=c.algorithm, score=c.score,
                      success_rate=(c.metrics.get("success_rate") or {}).get("mean"), features=c.features)
            for d, c, _ in shown
        ],
    )
