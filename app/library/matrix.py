"""The library's feature matrix as arrays: the snapshot a matcher holds, the array work of
bringing it forward by changed rows, and the k-d tree's exact queries (app.library.matcher owns
the caching, the loading and the background builds).

Distance follows auto-sklearn's meta-learning warm start (kND): min-max scale each feature over
the library plus the query, then a weighted L1 distance, here divided by the total weight so that
it lies in [0, 1].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from app.library.features import FEATURES

# Task type and team structure matter more than map details: a containment policy and a
# formation policy need different things, and team size changes the graph attention's work.
WEIGHTS: dict[str, float] = {name: 1.0 for name in FEATURES} | {
    "containment": 4.0,
    "log_agents": 2.0,
    "log_k": 2.0,
}
_W = np.array([WEIGHTS[n] for n in FEATURES]) / sum(WEIGHTS.values())
# A tree built under another scaling is kept while no feature's weight per unit has shrunk below
# this share of what it was: distances under the new scaling are then bounded by the old ones.
TREE_SHRINK = 0.5
NO_ROWS = np.zeros(0, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Snapshot:
    token: str
    ids: np.ndarray  # (N,) case ids as UTF-8 bytes (`id_array`), in increasing order
    algorithms: tuple[str, ...]  # the distinct algorithm names, indexed by `codes`
    codes: np.ndarray  # (N,) each case's algorithm as an index into `algorithms`
    matrix: np.ndarray  # (N, F) features in FEATURES order
    lo: np.ndarray  # (F,) column minima
    hi: np.ndarray  # (F,) column maxima
    scale: np.ndarray  # (F,) weight / span over the library alone
    tree: cKDTree | None  # over matrix * scale (of the rows it was built on), for in-range queries
    version: int = 0  # library_state.version this matrix is at
    # After an incremental update and until the tree is rebuilt: the case ids of the tree's points
    # (None: the tree's points are this snapshot's rows), the ids changed since it was built (their
    # points are no longer rows), and the rows of those that are active now, which the tree lacks.
    tree_ids: np.ndarray | None = None
    # The scale the tree's points were built with, when a change has moved the range since (None:
    # `scale` itself); each weight at most 1/TREE_SHRINK times smaller than now.
    tree_scale: np.ndarray | None = None
    stale: frozenset[str] = frozenset()
    extra: np.ndarray = dataclasses.field(default_factory=lambda: NO_ROWS)
    # How many rows hold each column's minimum and maximum (None: not counted).
    at_lo: np.ndarray | None = None
    at_hi: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def case_id(self, row: int) -> str:
        return str(self.ids[row].decode())


def id_array(ids: Collection[str]) -> np.ndarray:
    """Case ids as a fixed-width bytes array: copied as one block of memory, where an array of
    Python strings costs a reference-count update per id (100,000 ids: 0.3 against 3 ms per copy,
    and an incremental update copies them once). UTF-8 keeps the order of the strings."""
    return np.array([i.encode() for i in ids], dtype=bytes) if len(ids) else np.zeros(0, "S1")


@dataclass(frozen=True)
class Match:
    index: int
    case_id: str
    distance: float
    parts: dict[str, float]  # each feature's share of the distance


def splice(
    old: np.ndarray,
    removed: np.ndarray,
    place: np.ndarray,
    new: np.ndarray,
    spare: np.ndarray | None = None,
) -> np.ndarray:
    """`old` without the rows `removed` and with new[j] before old[place[j]] (both sorted), by
    slices: one copy of the array, O(changed) steps. Written into the first rows of `spare` when
    it fits (dtype, row shape, length), else into a new array."""
    dtype = np.result_type(old.dtype, new.dtype)  # bytes ids: as wide as the widest
    shape = (len(old) - len(removed) + len(new), *old.shape[1:])
    fits = spare is not None and spare.dtype == dtype and spare.shape[1:] == shape[1:]
    if spare is not None and fits and len(spare) >= shape[0]:
        out = spare[: shape[0]]
    else:
        out = np.empty(shape, dtype=dtype)
    src = dst = i = j = 0
    while i < len(removed) or j < len(place):
        insert = j < len(place) and (i == len(removed) or place[j] <= removed[i])
        stop = int(place[j] if insert else removed[i])
        out[dst : dst + stop - src] = old[src:stop]
        dst += stop - src
        if insert:
            out[dst] = new[j]
            dst, src, j = dst + 1, stop, j + 1
        else:
            src, i = stop + 1, i + 1
    out[dst:] = old[src:]
    return out


def spare_for(snap: Snapshot, rows: int) -> dict[str, np.ndarray]:
    """Buffers for the next splice of this snapshot's arrays, `rows` longer, every page written
    once. A fresh 15 MB array (100,000 cases) costs its page faults on the first write, 10 to 30
    ms on a virtual machine against 2 ms for the copy itself (docs/benchmarks.md): paid here, in
    the background, instead of in the first request after a change."""
    out = {}
    for name in ("ids", "matrix", "codes"):
        like: np.ndarray = getattr(snap, name)
        buf = np.empty((len(like) + rows, *like.shape[1:]), dtype=like.dtype)
        buf.view(np.uint8).fill(0)
        out[name] = buf
    return out


def extremes(
    snap: Snapshot, gone: np.ndarray, out: np.ndarray, added: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Column minima and maxima of `out` (the snapshot less `gone` plus `added`) and how many rows
    hold each: a column is scanned again only when a removal took its last holder of an extreme."""
    if not len(out):
        zero = np.zeros(len(FEATURES))
        return (
            zero,
            zero.copy(),
            np.zeros(len(FEATURES), np.int64),
            np.zeros(len(FEATURES), np.int64),
        )
    if not len(snap) or snap.at_lo is None or snap.at_hi is None:
        return extremes_of(out)
    lo, hi = snap.lo.copy(), snap.hi.copy()
    at_lo = snap.at_lo - (gone == lo).sum(axis=0)
    at_hi = snap.at_hi - (gone == hi).sum(axis=0)
    if len(added):
        low, high = added.min(axis=0), added.max(axis=0)
        at_lo[low < lo], at_hi[high > hi] = 0, 0
        lo, hi = np.minimum(lo, low), np.maximum(hi, high)
        at_lo += (added == lo).sum(axis=0)
        at_hi += (added == hi).sum(axis=0)
    lost = np.flatnonzero((at_lo == 0) | (at_hi == 0))
    if len(lost):
        part = extremes_of(out[:, lost])
        lo[lost], hi[lost], at_lo[lost], at_hi[lost] = part
    return lo, hi, at_lo, at_hi


def extremes_of(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    lo, hi = matrix.min(axis=0), matrix.max(axis=0)
    return lo, hi, (matrix == lo).sum(axis=0), (matrix == hi).sum(axis=0)


def shrink(scale: np.ndarray, built: np.ndarray) -> float:
    """The smallest ratio of a feature's weight per unit now to when the tree was built (over the
    features the tree weighs; 0 when one of them no longer counts)."""
    on = built > 0
    if not on.any() or bool(np.any(scale[on] <= 0)):
        return 0.0
    return float(np.min(scale[on] / built[on]))


def l1(rows: np.ndarray, q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The scaled L1 distance of each row to q. Summed per row, not as a matrix-vector product: BLAS
    rounds rows in its unrolled tail differently from the rest, so equal rows would get distances
    an ulp apart and the tie-break by case id would depend on where a row sits (seen on CI). One
    temporary, worked in place: at 100,000 rows 6.3 ms, against 8.7 for the product."""
    d = rows - q
    np.abs(d, out=d)
    d *= scale
    return d.sum(axis=1)


def scale_of(span: np.ndarray) -> np.ndarray:
    return np.divide(_W, span, out=np.zeros_like(span), where=span > 0)


def in_tree(snap: Snapshot, q: np.ndarray, k: int, exclude: Collection[str]) -> np.ndarray | None:
    """Candidate rows for an in-range query from the tree, a superset of the k nearest; None when
    the tree cannot vouch for them. Inside the library's range the scaling is the library's own, so
    the tree's L1 distance is exactly the kND distance; a few spare neighbours absorb exclusions and
    ties, and as many again as the tree holds points that are no longer rows."""
    assert snap.tree is not None
    built = snap.tree_scale if snap.tree_scale is not None else snap.scale
    spare = min(snap.tree.n, k + len(exclude) + len(snap.stale) + 4)
    _, points = snap.tree.query(q * built, k=spare, p=1)
    idx = tree_rows(snap, np.atleast_1d(points), exclude)
    if snap.tree_scale is None:
        if len(idx) < k:
            return idx
        dist = l1(snap.matrix[idx], q, snap.scale)
        kth = float(np.partition(dist, k - 1)[k - 1])
        if dist.max() > kth:
            return idx  # a candidate beyond the k-th: no row tied with it was left out
        # Rows tied with the k-th may lie beyond the spare neighbours: take them all, so that the
        # tie-break by case id is over every one of them.
        ball = snap.tree.query_ball_point(q * built, r=kth * (1 + 1e-9) + 1e-12, p=1)
        return tree_rows(snap, np.asarray(ball, dtype=np.int64), exclude)
    # Built under an older scaling: every row within the k-th best distance now lies within that
    # distance / shrink under the old one, so one ball query finds them all.
    dist = l1(snap.matrix[idx], q, snap.scale)
    if len(dist) < k:
        return None
    bound = float(np.partition(dist, k - 1)[k - 1]) / shrink(snap.scale, built)
    ball = snap.tree.query_ball_point(q * built, r=bound * (1 + 1e-9) + 1e-12, p=1)
    return tree_rows(snap, np.asarray(ball, dtype=np.int64), exclude)


def tree_rows(snap: Snapshot, points: np.ndarray, exclude: Collection[str]) -> np.ndarray:
    """The rows of these tree points that are still rows, the changed rows beside, less `exclude`."""
    idx = points.astype(np.int64)
    if snap.tree_ids is not None:  # cases changed since the tree was built
        tree_ids = snap.tree_ids[idx]
        live = tree_ids[[c.decode() not in snap.stale for c in tree_ids]]
        idx = np.concatenate([np.searchsorted(snap.ids, live), snap.extra]).astype(np.int64)
    return np.array([i for i in idx if snap.case_id(i) not in exclude], dtype=np.int64)
