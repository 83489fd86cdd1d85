"""The matcher: the active cases' features as one in-process matrix, refreshed when the library changes.

Selection reads one row (`library_state.token`) per request; only when the token differs from the
one the matrix was loaded under does it read the cases again. A query inside the library's range
(every feature between the library's minimum and maximum, the usual case for a large library) is
answered exactly by a k-d tree over the scaled features (L1); any other query, or one restricted to
some algorithms, by one NumPy pass over the (N, F) array (docs/benchmarks.md has the timings).
Each process (API, every worker) has its own matrix per database.

Distance follows auto-sklearn's meta-learning warm start (kND): min-max scale each feature over
the library plus the query, then a weighted L1 distance, here divided by the total weight so that
it lies in [0, 1].
"""

from __future__ import annotations

import threading
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.cognition.features import FEATURE_VERSION, FEATURES, extract, vector
from app.cognition.library import state_token
from app.models import Case, Spec
from sim.spec import ScenarioSpec

# Task type and team structure matter more than map details: a containment policy and a
# formation policy need different things, and team size changes the graph attention's work.
WEIGHTS: dict[str, float] = {name: 1.0 for name in FEATURES} | {
    "containment": 4.0,
    "log_agents": 2.0,
    "log_k": 2.0,
}
_W = np.array([WEIGHTS[n] for n in FEATURES]) / sum(WEIGHTS.values())
# Below this many cases a full NumPy pass is as fast as a k-d tree and needs no build.
TREE_FROM = 5000


@dataclass(frozen=True)
class Snapshot:
    token: str
    ids: np.ndarray  # (N,) case ids
    algorithms: tuple[str, ...]  # the distinct algorithm names, indexed by `codes`
    codes: np.ndarray  # (N,) each case's algorithm as an index into `algorithms`
    matrix: np.ndarray  # (N, F) features in FEATURES order
    lo: np.ndarray  # (F,) column minima
    hi: np.ndarray  # (F,) column maxima
    scale: np.ndarray  # (F,) weight / span over the library alone
    tree: cKDTree | None  # over matrix * scale, for queries inside the library's range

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
    # The features come out of the JSON column as floats in SQL: at 100k cases this is several
    # times faster than decoding every dict in Python.
    columns = [Case.features[name].as_float() for name in FEATURES]
    rows = session.execute(
        select(Case.id, Case.algorithm, Case.feature_version, Case.spec_id, *columns)
        .where(Case.status == "active")
        .order_by(Case.id)
    ).all()
    matrix = np.array([r[4:] for r in rows], dtype=np.float64).reshape(len(rows), len(FEATURES))
    stale = [i for i, r in enumerate(rows) if r.feature_version != FEATURE_VERSION]
    if stale:  # extracted by an older version: re-extract from the stored spec, here only
        bodies: dict[str, dict[str, Any]] = dict(
            session.execute(
                select(Spec.id, Spec.body).where(Spec.id.in_({rows[i].spec_id for i in stale}))
            ).all()
        )
        for i in stale:
            matrix[i] = vector(extract(ScenarioSpec.from_dict(bodies[rows[i].spec_id])))
    return build(token, [r.id for r in rows], [r.algorithm for r in rows], matrix)


def build(token: str, ids: list[str], algorithms: list[str], matrix: np.ndarray) -> Snapshot:
    names = tuple(sorted(set(algorithms)))
    code = {n: i for i, n in enumerate(names)}
    lo = matrix.min(axis=0) if len(ids) else np.zeros(len(FEATURES))
    hi = matrix.max(axis=0) if len(ids) else np.zeros(len(FEATURES))
    scale = _scale(hi - lo)
    return Snapshot(
        token=token,
        ids=np.array(ids, dtype=object),
        algorithms=names,
        codes=np.array([code[a] for a in algorithms], dtype=np.int64),
        matrix=matrix,
        lo=lo,
        hi=hi,
        scale=scale,
        tree=cKDTree(matrix * scale) if len(ids) >= TREE_FROM else None,
    )


def _scale(span: np.ndarray) -> np.ndarray:
    return np.divide(_W, span, out=np.zeros_like(span), where=span > 0)


def nearest(
    snap: Snapshot,
    query: dict[str, float],
    k: int,
    *,
    algorithms: Collection[str] | None = None,
    exclude: Collection[str] = (),
) -> list[Match]:
    """The k nearest cases to the query, nearest first (ties by case id)."""
    if not len(snap):
        return []
    q = np.array(vector(query))
    restricted = algorithms is not None and not set(snap.algorithms) <= set(algorithms)
    if snap.tree is not None and not restricted and bool(np.all((snap.lo <= q) & (q <= snap.hi))):
        # Inside the library's range the scaling is the library's own, so the tree's L1 distance
        # is exactly the kND distance; a few spare neighbours absorb exclusions and ties.
        spare = min(len(snap), k + len(exclude) + 4)
        dist, idx = snap.tree.query(q * snap.scale, k=spare, p=1)
        idx = np.array(
            [i for i in np.atleast_1d(idx) if snap.ids[i] not in exclude], dtype=np.int64
        )
        scale = snap.scale
        dist = np.abs(snap.matrix[idx] - q) @ scale
    else:
        scale = _scale(np.maximum(snap.hi, q) - np.minimum(snap.lo, q))
        dist = np.abs(snap.matrix - q) @ scale
        if restricted:
            allowed = [i for i, n in enumerate(snap.algorithms) if n in algorithms]  # type: ignore[operator]
            dist[~np.isin(snap.codes, allowed)] = np.inf
        if exclude:
            dist[np.isin(snap.ids, list(exclude))] = np.inf
        idx = np.arange(len(snap))
        if len(dist) > k:
            part = np.argpartition(dist, k - 1)[:k]
            idx, dist = idx[part], dist[part]
    keep = np.isfinite(dist)
    idx, dist = idx[keep], dist[keep]
    order = np.lexsort((snap.ids[idx], dist))[:k]
    return [
        Match(
            int(idx[j]),
            str(snap.ids[idx[j]]),
            float(dist[j]),
            {n: float(v) for n, v in zip(FEATURES, np.abs(snap.matrix[idx[j]] - q) * scale)},
        )
        for j in order
    ]
