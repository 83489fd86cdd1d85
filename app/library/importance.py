"""Which hyperparameters matter, read from the library's history.

Every result the library holds of an algorithm (the newest MAX_RESULTS) is a trial: its
hyperparameters and its score. A score mostly says how hard the case is, so each is taken relative
to the mean score of its case's results of that algorithm: what is left is what the configuration
changed. Optuna's PED-ANOVA evaluator (`optuna.importance.get_param_importances`; fANOVA would
need scikit-learn) then says how much each hyperparameter sets the best quarter of those results
apart. Hyperparameters that never varied in the history are not ranked (nothing is known of
them). Computed once per library version and algorithm in each process.
"""

from __future__ import annotations

import threading
import warnings
from collections import defaultdict
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.library.service import state
from app.models import Case, CaseResult
from learn import registry

# Below this many results (or two cases) the ranking would describe noise.
MIN_RESULTS = 8
MIN_CASES = 2
# The newest results only: the ranking is paid once per library version and algorithm, and the
# Algorithms page asks for every algorithm. 500 results with all 18 hyperparameters varied take
# 0.5 s on this machine (study built with one add_trials; a trial at a time, 2,000 took 2.5 s).
MAX_RESULTS = 500

_cache: dict[tuple[str, str, str], dict[str, Any]] = {}
_lock = threading.Lock()


def importances(session: Session, algorithm: str) -> dict[str, Any]:
    """{"results", "cases", "importances": {name: share} best first, or None and "why"}."""
    _, token = state(session)
    key = (str(session.get_bind().engine.url), algorithm, token)
    with _lock:
        if key in _cache:
            return _cache[key]
    out = _compute(session, algorithm)
    with _lock:
        if len(_cache) > 64:
            _cache.clear()
        _cache[key] = out
    return out


def _compute(session: Session, algorithm: str) -> dict[str, Any]:
    rows = session.execute(
        select(CaseResult.case_id, CaseResult.hyperparameters, CaseResult.score)
        .join(Case, Case.id == CaseResult.case_id)
        .where(CaseResult.algorithm == algorithm, Case.status == "active")
        .order_by(CaseResult.created_at.desc(), CaseResult.id)
        .limit(MAX_RESULTS)
    ).all()
    by_case: dict[str, list[tuple[dict[str, Any], float]]] = defaultdict(list)
    for case_id, hp, score in rows:
        by_case[case_id].append((hp, score))
    # A case with one result says nothing about what a change does there.
    pairs = [
        (hp, score - sum(s for _, s in results) / len(results))
        for results in by_case.values()
        if len(results) > 1
        for hp, score in results
    ]
    cases = sum(1 for r in by_case.values() if len(r) > 1)
    base: dict[str, Any] = {"results": len(pairs), "cases": cases, "importances": None}
    if len(pairs) < MIN_RESULTS or cases < MIN_CASES:
        return {
            **base,
            "why": f"needs {MIN_RESULTS} results over {MIN_CASES} cases with more than one "
            f"result each; the library has {len(pairs)} over {cases}",
        }
    dists = distributions(algorithm, {})
    varied = [name for name in dists if len({repr(hp.get(name)) for hp, _ in pairs}) > 1]
    if not varied:
        return {**base, "why": "no hyperparameter varied across the library's results"}
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optuna's experimental-feature warnings
        trials = []
        for hp, value in pairs:
            params = {k: hp[k] for k in varied if k in hp}
            if len(params) < len(varied):
                continue
            try:
                trials.append(
                    optuna.trial.create_trial(
                        params=params, distributions={k: dists[k] for k in params}, value=value
                    )
                )
            except ValueError:  # a value outside today's registry space: not evidence here
                continue
        study = optuna.create_study(direction="maximize")
        study.add_trials(trials)  # one call: far cheaper than a trial at a time
        if len(study.trials) < MIN_RESULTS:
            return {**base, "why": "too few results inside today's search space"}
        ranked = optuna.importance.get_param_importances(
            study, evaluator=optuna.importance.PedAnovaImportanceEvaluator(target_quantile=0.25)
        )
    return {
        **base,
        "importances": {k: round(float(v), 4) for k, v in ranked.items()},
        "why": f"PED-ANOVA over {len(study.trials)} results of {cases} cases, each relative to its case's mean",
    }


def distributions(algorithm: str, fixed: dict[str, Any]) -> dict[str, Any]:
    """Optuna distributions of the algorithm's registry space, less the fixed hyperparameters."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution

    out: dict[str, Any] = {}
    for p in registry.get(algorithm).space():
        if p["name"] in fixed:
            continue
        if p["type"] in ("bool", "categorical"):
            out[p["name"]] = CategoricalDistribution(p["choices"])
        elif p["low"] is not None and p["high"] is not None and p["tunable"]:
            cls = IntDistribution if p["type"] == "int" else FloatDistribution
            out[p["name"]] = cls(p["low"], p["high"], log=p["log"])
    return out
