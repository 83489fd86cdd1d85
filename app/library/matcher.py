"""The matcher: the active cases' features as one in-process matrix, refreshed when the library changes.

Selection reads one row (`library_state`: version and token) per request; only when the token
differs from the one the matrix was loaded under does it look at the library again. Every change
records which cases it touched (`library_changes`, one row per version), so the matrix is brought
forward by reading only those rows and replacing, inserting or removing them in a copy of the arrays
(rows stay in case-id order, so the result is row for row what a full reload gives). The k-d tree
is then rebuilt in a background thread; until it is ready, queries use the old tree for the
unchanged rows plus an exact pass over the changed ones, or, when the change moved the library's
range (and so its scaling), the exact NumPy pass over the whole matrix. A full reload remains for
the first load, a change not itemised (`bump` without ids), a gap the pruned log no longer covers,
and a matrix loaded inside a transaction that was rolled back (its token is on no committed row).

A query inside the library's range (every feature between the library's minimum and maximum, the
usual case for a large library) is answered exactly by the k-d tree over the scaled features (L1);
any other query, or one restricted to some algorithms, by one NumPy pass over the (N, F) array
(docs/benchmarks.md has the timings). Each process (API, every worker) has its own matrix per
database. The array work and the tree's queries are app.library.matrix; this module owns the
caching, loading and background builds.

Distance follows auto-sklearn's meta-learning warm start (kND): min-max scale each feature over
the library plus the query, then a weighted L1 distance, here divided by the total weight so that
it lies in [0, 1].
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import threading
from collections.abc import Collection, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session

from app import timing
from app.library.features import FEATURE_VERSION, FEATURES, extract, vector
from app.library.matrix import (
    NO_ROWS,
    TREE_SHRINK,
    Match,
    Snapshot,
    extremes,
    extremes_of,
    id_array,
    in_tree,
    l1,
    scale_of,
    shrink,
    spare_for,
    splice,
)
from app.library.service import state
from app.models import Case, LibraryChange, Spec
from sim.spec import ScenarioSpec

# Below this many cases a full NumPy pass is as fast as a k-d tree and needs no build.
TREE_FROM = 5000
# Case ids per query when reading changed rows (well under any driver's parameter limit).
ID_CHUNK = 5000
# Beyond this many changes since the tree was built, queries take the full pass until it is rebuilt.
STALE_MAX = 2000
# Rows of headroom in the pre-faulted buffers a library change is spliced into.
SPARE_ROWS = 256


_cache: dict[str, Snapshot] = {}
_lock = threading.Lock()
_builders: dict[str, threading.Thread] = {}
# Per key: buffers for the next change's splice, written once in the background (`spare_for`).
_spares: dict[str, dict[str, np.ndarray]] = {}
# How each snapshot came about, per process: "full" reloads and "incremental" updates.
counts: dict[str, int] = {"full": 0, "incremental": 0, "trees": 0}


def snapshot(session: Session) -> Snapshot:
    """The matrix of the library this session sees, brought forward only when its token changed."""
    with timing.phase("library"):
        version, token = state(session)
    key = str(session.get_bind().engine.url)
    snap = _cache.get(key)
    if snap is not None and snap.token == token:
        return snap
    with _lock, timing.phase("refresh"):
        snap = _cache.get(key)
        if snap is None or snap.token != token:
            spare = _spares.pop(key, None)
            moved = advance(session, snap, spare) if snap is not None else None
            if moved is None:
                snap = load(session, token, version)
                counts["full"] += 1
            else:
                # Nothing was spliced: the buffers wait for the next change.
                if spare is not None and snap is not None and moved.ids is snap.ids:
                    _spares[key] = spare
                snap = moved
                counts["incremental"] += 1
            _cache[key] = snap
            with timing.phase("spawn"):
                _build_later(key, snap)
    return snap


def _columns() -> list[Any]:
    # The features come out of the JSON column as floats in SQL: at 100k cases this is several
    # times faster than decoding every dict in Python.
    return [
        Case.id,
        Case.algorithm,
        Case.feature_version,
        Case.spec_id,
        *(Case.features[name].as_float() for name in FEATURES),
    ]


# Built once: composing the 14 feature expressions and their cache key took 2 of the 3 ms of
# reading a few changed rows, on the first request after every change.
_CHANGED_ROWS = select(*_columns()).where(
    Case.id.in_(bindparam("ids", expanding=True)), Case.status == "active"
)


def _rows(session: Session, rows: Sequence[Any]) -> tuple[list[str], list[str], np.ndarray]:
    """Ids, algorithms and feature matrix of case rows (of `_columns`), in case-id order."""
    rows = sorted(rows, key=lambda r: r.id)  # Python's string order, whatever the collation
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
    return [r.id for r in rows], [r.algorithm for r in rows], matrix


def load(session: Session, token: str, version: int = 0) -> Snapshot:
    """Every active case, read afresh."""
    rows = session.execute(select(*_columns()).where(Case.status == "active")).all()
    ids, algorithms, matrix = _rows(session, rows)
    return build(token, ids, algorithms, matrix, version=version)


def build(
    token: str,
    ids: list[str],
    algorithms: list[str],
    matrix: np.ndarray,
    *,
    version: int = 0,
    tree: bool = True,
) -> Snapshot:
    names = tuple(sorted(set(algorithms)))
    code = {n: i for i, n in enumerate(names)}
    zero = np.zeros(len(FEATURES))
    lo, hi, at_lo, at_hi = extremes_of(matrix) if len(ids) else (zero, zero, None, None)
    scale = scale_of(hi - lo)
    return Snapshot(
        token=token,
        ids=id_array(ids),
        algorithms=names,
        codes=np.array([code[a] for a in algorithms], dtype=np.int64),
        matrix=matrix,
        lo=lo,
        hi=hi,
        scale=scale,
        tree=cKDTree(matrix * scale) if tree and len(ids) >= TREE_FROM else None,
        version=version,
        at_lo=at_lo,
        at_hi=at_hi,
    )


def advance(
    session: Session, snap: Snapshot, spare: dict[str, np.ndarray] | None = None
) -> Snapshot | None:
    """The snapshot brought forward by the changes logged since its version; None when the log
    cannot vouch for it (its version is not a committed one, or is pruned, or a change after it is
    not itemised), and the caller reloads in full. `spare`: buffers to splice into (`apply`)."""
    log = session.execute(
        select(LibraryChange.version, LibraryChange.token, LibraryChange.case_ids)
        .where(LibraryChange.version >= snap.version)
        .order_by(LibraryChange.version)
    ).all()
    if len(log) < 2 or log[0].version != snap.version or log[0].token != snap.token:
        return None
    changed: set[str] = set()
    for entry in log[1:]:
        if entry.case_ids is None:
            return None
        changed.update(entry.case_ids)
    wanted = sorted(changed)
    rows: list[Any] = []
    for i in range(0, len(wanted), ID_CHUNK):
        rows += session.execute(_CHANGED_ROWS, {"ids": wanted[i : i + ID_CHUNK]}).all()
    ids, algorithms, matrix = _rows(session, rows)
    with timing.phase("apply"):
        return apply(
            snap,
            wanted,
            ids,
            algorithms,
            matrix,
            token=log[-1].token,
            version=log[-1].version,
            spare=spare,
        )


def apply(
    snap: Snapshot,
    changed: Sequence[str],
    ids: list[str],
    algorithms: list[str],
    matrix: np.ndarray,
    *,
    token: str,
    version: int,
    spare: dict[str, np.ndarray] | None = None,
) -> Snapshot:
    """Remove every `changed` case from the snapshot and insert the rows given (the changed cases
    that are active now, in id order): the arrays a full load would read, in one copy of each and
    O(changed) work besides (the range is kept up to date from how many rows hold each extreme).
    The copies go into `spare`'s buffers where they fit (`spare_for`); the result owns them."""
    spare = spare or {}
    n, width = len(snap), len(FEATURES)
    gone = id_array(sorted(changed))
    at = np.searchsorted(snap.ids, gone) if n else np.zeros(len(gone), dtype=np.int64)
    hit = at < n
    removed = at[hit][snap.ids[at[hit]] == gone[hit]].astype(np.int64)  # sorted old rows
    new_ids = id_array(ids)
    # Each new row goes before old row `place` (a replaced case's new row before its old one).
    place = np.searchsorted(snap.ids, new_ids).astype(np.int64) if n else np.zeros(len(ids), int)
    matrix = matrix.reshape(len(ids), width)
    # A change that moves no row and no feature (a new incumbent or a re-test: the common change
    # of self-learning) leaves the ids, the matrix, its range and the tree as they are.
    in_place = np.array_equal(removed, place) and len(removed) == len(changed)
    in_place = in_place and np.array_equal(snap.matrix[removed], matrix)
    out_ids = snap.ids if in_place else splice(snap.ids, removed, place, new_ids, spare.get("ids"))
    out_matrix = (
        snap.matrix
        if in_place
        else splice(snap.matrix, removed, place, matrix, spare.get("matrix"))
    )
    # Algorithm codes over the union of names, then over the names still in use (sorted, as build).
    union = sorted(set(snap.algorithms) | set(algorithms))
    remap = np.array([union.index(a) for a in snap.algorithms], dtype=np.int64)
    new_codes = np.array([union.index(a) for a in algorithms], dtype=np.int64)
    same = list(snap.algorithms) == union
    codes = splice(
        snap.codes if same else remap[snap.codes],
        removed,
        place,
        new_codes,
        None if in_place else spare.get("codes"),  # an unused spare goes back (`snapshot`)
    )
    used = np.bincount(codes, minlength=len(union)) > 0
    names = tuple(name for name, u in zip(union, used) if u)
    if not used.all():
        codes = (np.cumsum(used) - 1)[codes]
    if in_place:
        return dataclasses.replace(
            snap,
            token=token,
            version=version,
            algorithms=names,
            codes=codes.astype(np.int64, copy=False),
        )
    lo, hi, at_lo, at_hi = extremes(snap, snap.matrix[removed], out_matrix, matrix)
    scale = scale_of(hi - lo)
    tree, tree_ids, tree_scale, stale, extra = None, None, None, frozenset[str](), NO_ROWS
    built = snap.tree_scale if snap.tree_scale is not None else snap.scale
    if snap.tree is not None and shrink(scale, built) >= TREE_SHRINK:
        # The old tree still holds every unchanged row exactly (under its own scaling, which
        # bounds the new one); the changed ones that are active now are scanned exactly beside it.
        grown = snap.stale | frozenset(changed)
        if len(grown) <= STALE_MAX:
            tree, tree_ids = snap.tree, snap.tree_ids if snap.tree_ids is not None else snap.ids
            tree_scale = None if np.array_equal(scale, built) else built
            stale = grown
            wanted = id_array(sorted(stale))
            at = np.searchsorted(out_ids, wanted)
            ok = at < len(out_ids)
            extra = at[ok][out_ids[at[ok]] == wanted[ok]].astype(np.int64)
    return Snapshot(
        token=token,
        ids=out_ids,
        algorithms=names,
        codes=codes.astype(np.int64, copy=False),
        matrix=out_matrix,
        lo=lo,
        hi=hi,
        scale=scale,
        tree=tree,
        version=version,
        tree_ids=tree_ids,
        tree_scale=tree_scale,
        stale=stale,
        extra=extra,
        at_lo=at_lo,
        at_hi=at_hi,
    )


def _wants_tree(snap: Snapshot) -> bool:
    return len(snap) >= TREE_FROM and (snap.tree is None or snap.tree_ids is not None)


def _needs_work(key: str, snap: Snapshot) -> bool:
    return _wants_tree(snap) or (len(snap) >= TREE_FROM and key not in _spares)


def _build_later(key: str, snap: Snapshot) -> None:
    """Rebuild the tree of the key's latest snapshot, and the buffers for its next change, in a
    background thread (one per key). Called with _lock held."""
    if not _needs_work(key, snap) or (key in _builders and _builders[key].is_alive()):
        return
    thread = threading.Thread(target=_build_trees, args=(key,), name="matcher-tree", daemon=True)
    _builders[key] = thread
    thread.start()


def _build_trees(key: str) -> None:
    # Below the request threads: numpy and cKDTree release the GIL, so this thread only yields CPU.
    with contextlib.suppress(AttributeError, OSError):  # per-thread niceness is Linux's
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    while True:
        with _lock:
            snap = _cache.get(key)
            if snap is None or not _needs_work(key, snap):
                _builders.pop(key, None)
                return
        if not _wants_tree(snap):
            spare = spare_for(snap, SPARE_ROWS)  # numpy releases the GIL while it writes
            with _lock:
                _spares[key] = spare
            continue
        tree = cKDTree(snap.matrix * snap.scale)  # the GIL is released while it builds
        with _lock:
            if _cache.get(key) is snap:  # otherwise a newer change came in: build for that one
                _cache[key] = dataclasses.replace(
                    snap,
                    tree=tree,
                    tree_ids=None,
                    tree_scale=None,
                    stale=frozenset(),
                    extra=NO_ROWS,
                )
                counts["trees"] += 1


@timing.phase("match")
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
    found = None
    if snap.tree is not None and not restricted and bool(np.all((snap.lo <= q) & (q <= snap.hi))):
        found = in_tree(snap, q, k, exclude)
    if found is not None:
        idx, scale = found, snap.scale
        dist = l1(snap.matrix[idx], q, scale)
    else:
        scale = scale_of(np.maximum(snap.hi, q) - np.minimum(snap.lo, q))
        dist = l1(snap.matrix, q, scale)
        if restricted:
            allowed = [i for i, n in enumerate(snap.algorithms) if n in algorithms]  # type: ignore[operator]
            dist[~np.isin(snap.codes, allowed)] = np.inf
        if exclude:
            dist[np.isin(snap.ids, id_array(list(exclude)))] = np.inf
        idx = np.arange(len(snap))
        if len(dist) > k:
            # Every row tied with the k-th joins, so that the tie-break by case id below is over
            # all of them: argpartition alone keeps an arbitrary one of equal rows.
            kth = np.partition(dist, k - 1)[k - 1]
            part = np.flatnonzero(dist <= kth)
            idx, dist = idx[part], dist[part]
    keep = np.isfinite(dist)
    idx, dist = idx[keep], dist[keep]
    order = np.lexsort((snap.ids[idx], dist))[:k]
    return [
        Match(
            int(idx[j]),
            snap.case_id(idx[j]),
            float(dist[j]),
            {n: float(v) for n, v in zip(FEATURES, np.abs(snap.matrix[idx[j]] - q) * scale)},
        )
        for j in order
    ]
