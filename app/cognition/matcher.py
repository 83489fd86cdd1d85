"""The matcher: the active cases' features as one in-process matrix, refreshed when the library changes.

Selection reads one row (`library_state.token`) per request; only when the token differs from the
one the matrix was loaded under does it read the cases again. Distances are then one NumPy pass
over an (N, F) array, so a request costs the same few milliseconds at 100k cases as at 1k
(docs/benchmarks.md). Each process (API, every worker) has its own matrix per database.

Distance follows auto-sklearn's meta-learning warm start (kND): min-max scale each feature over
the library plus the query, then a weighted L1 distance, here divided by the total weight so that
it lies in [0, 1].
"""

from __future__ import annotations

import threading
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.cognition.features import FEATURE_VERSION, FEATURES, extract, vector
from app.cognition.library import state_token
from app.models import Case, Spec
from sim.spec import ScenarioSpec

# Task type and team structure matter more than map details: a containment policy and a
# formation policy need different things, and team size changes the graph attention's work.
WEIGHTS: dict[str, float] = {name: 1.0 for name in FEATURES} | {"containment": 4.0, "log_agents": 2.0, "log_k": 2.0}
_W = np.array([WEIGHTS[n] for n in FEATURES]) / sum(WEIGHTS.values())


@dataclass(frozen=True)
class Snapshot:
    token: str
    ids: np.ndarray  # (N,) case ids
    algorithms: tuple[str, ...]  # the distinct algorithm names, indexed by `codes`
    codes: np.ndarray  # (N,) each case's algorithm as an index into `algorithms`
    matrix: np.ndarray  # (N, F) features in FEATURES order
    lower: np.ndarray  # (N,) Score.lower of each case's incumbent
    restarts: np.ndarray  # (N,)
    lo: np.ndarray  # (F,) column minima
    hi: np.ndarray  # (F,) column maxima

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Match:
    index: int
    case_id: str
    distance: float
    parts: dict[str, float]  # each feature's share of the distance


_cache: dict[str, Snapshot] = {}
_lock = threading.Lock()


def snapshot(session: Session) -> Snapshot:
    """The matrix of the library this session sees, reloaded only when its token changed."""
    token = state_token(session)
    key = str(session.get_bind().engine.url)
    snap = _cache.get(key)
    if snap is not None and snap.token == token:
        return snap
    with _lock:
        snap = _cache.get(key)
        if snap is None or snap.token != token:
            snap = load(session, token)
            _cache[key] = snap
    return snap


def load(session: Session, token: str) -> Snapshot:
    rows = session.execute(
        select(Case.id, Case.feature_version, Case.features, Case.algorithm, Case.score_lower, Case.restarts,
               Case.spec_id).where(Case.status == "active").order_by(Case.id)
    ).all()
    stale = {r.spec_id for r in rows if r.feature_version != FEATURE_VERSION}
    bodies = dict(session.execute(select(Spec.id, Spec.body).where(Spec.id.in_(stale))).all()) if stale else {}
    feats = [vector(r.features) if r.feature_version == FEATURE_VERSION
             else vector(extract(ScenarioSpec.from_dict(bodies[r.spec_id]))) for r in rows]
    matrix = np.array(feats, dtype=np.float64).reshape(len(rows), len(FEATURES))
    names = tuple(sorted({r.algorithm for r in rows}))
    code = {n: i for i, n in enumerate(names)}
    return Snapshot(
        token=token,
        ids=np.array([r.id for r in rows], dtype=object),
        algorithms=names,
        codes=np.array([code[r.algorithm] for r in rows], dtype=np.int64),
        matrix=matrix,
        lower=np.array([r.score_lower for r in rows], dtype=np.float64),
        restarts=np.array([r.restarts for r in rows], dtype=np.int64),
        lo=matrix.min(axis=0) if len(rows) else np.zeros(len(FEATURES)),
        hi=matrix.max(axis=0) if len(rows) else np.zeros(len(FEATURES)),
    )


def nearest(snap: Snapshot, query: dict[str, float], k: int, *, algorithms: Collection[str] | None = None,
            exclude: Collection[str] = ()) -> list[Match]:
    """The k nearest cases to the query, nearest first (ties by case id)."""
    if not len(snap):
        return []
    q = np.array(vector(query))
    lo, hi = np.minimum(snap.lo, q), np.maximum(snap.hi, q)
    span = hi - lo
    scale = np.divide(_W, span, out=np.zeros_like(span), where=span > 0)
    contrib = np.abs(snap.matrix - q)
    dist = contrib @ scale
    if algorithms is not None and not set(snap.algorithms) <= set(algorithms):
        allowed = [i for i, n in enumerate(snap.algorithms) if n in algorithms]
        dist[~np.isin(snap.codes, allowed)] = np.inf
    if exclude:
        dist[np.isin(snap.ids, list(exclude))] = np.inf
    k = min(k, len(dist))
    idx = np.argpartition(dist, k - 1)[:k]
    idx = idx[np.isfinite(dist[idx])]
    idx = idx[np.lexsort((snap.ids[idx], dist[idx]))]
    return [
        Match(int(i), str(snap.ids[i]), float(dist[i]),
              {n: float(v) for n, v in zip(FEATURES, contrib[i] * scale)})
        for i in idx
    ]
