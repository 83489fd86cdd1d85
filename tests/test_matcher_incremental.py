"""The matcher brought forward from the change log equals a full reload, row for row and in every
query's answer, on real PostgreSQL (the per-test rolled-back transaction) and on SQLite (the
embedded default, same code path); and every writer of the library itemises what it changed."""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from sqlalchemy import delete, insert, select, update
from sqlalchemy.orm import Session

from app.db import engine_for, utcnow
from app.library import curation, exchange, matcher, matrix
from app.library.features import FEATURE_VERSION, FEATURES, extract
from app.library.service import KEEP_CHANGES, bump, state
from app.migrate import migrate_database
from app.models import Case, CaseEvent, CaseResult, LibraryChange, LibraryState, Spec, new_id
from app.scenarios import service as specs
from sim.spec import ScenarioSpec, SpecError
from tests.test_cognition import FORMATION, file

TREE_FROM = 60  # small enough that a test library of a few hundred cases has a tree
_seeds = itertools.count(10_000)


def settle(timeout: float = 60.0) -> None:
    """Wait for the matcher's background tree builds."""
    for thread in list(matcher._builders.values()):
        thread.join(timeout)


@pytest.fixture(autouse=True)
def small_tree(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(matcher, "TREE_FROM", TREE_FROM)
    yield
    settle()


def random_spec(rng: np.random.Generator, wide: bool = False) -> ScenarioSpec:
    top = 60.0 if wide else 12.0  # wide: beyond the library's range, so the scaling changes
    while True:
        try:
            if rng.random() < 0.5:
                return ScenarioSpec(
                    kind="formation",
                    n_agents=int(rng.integers(2, 30)),
                    n_landmarks=1,
                    map_size=float(rng.uniform(2, top)),
                    n_obstacles=int(rng.integers(0, 5)),
                    seed=next(_seeds),
                )
            m = int(rng.integers(2, 5))
            return ScenarioSpec(
                kind="containment",
                n_agents=m * int(rng.integers(2, 6)),
                n_landmarks=m,
                map_size=float(rng.uniform(3, top)),
                n_obstacles=int(rng.integers(0, 3)),
                seed=next(_seeds),
            )
        except SpecError:
            continue


def add_cases(
    session: Session, rng: np.random.Generator, count: int, *, wide: bool = False
) -> list[str]:
    """Insert specs and active cases in bulk (Core), without bumping; returns the case ids."""
    spec_rows, case_rows = [], []
    now = utcnow()
    for _ in range(count):
        spec = random_spec(rng, wide)
        sid = new_id()
        spec_rows.append(
            {
                "id": sid,
                "hash": specs.spec_hash(spec),
                "kind": spec.kind,
                "body": specs.canonical(spec),
                "created_at": now,
            }
        )
        case_rows.append(
            {
                "id": new_id(),
                "spec_id": sid,
                "feature_version": FEATURE_VERSION,
                "features": extract(spec),
                "algorithm": "crl_cbam" if rng.random() < 0.8 else "mappo",
                "hyperparameters": {},
                "score": 0.5,
                "score_std": 0.1,
                "score_lower": 0.4,
                "restarts": 2,
                "metrics": {},
                "origin": "seeded",
                "status": "active",
                "created_at": now,
                "updated_at": now,
                "improved_at": now,
            }
        )
    session.execute(insert(Spec), spec_rows)
    session.execute(insert(Case), case_rows)
    return [c["id"] for c in case_rows]


def change(session: Session, rng: np.random.Generator) -> None:
    """One library change of a random kind, logged with the cases it touched."""
    ids = list(session.scalars(select(Case.id).order_by(Case.id)))
    pick = [
        str(x) for x in rng.choice(ids, size=min(len(ids), int(rng.integers(1, 4))), replace=False)
    ]
    kind = rng.choice(
        [
            "append",
            "replace",
            "quarantine",
            "restore",
            "stale",
            "delete",
            "wide",
            "algo",
            "retest",
            "odd_id",
        ]
    )
    if kind == "append":
        bump(session, add_cases(session, rng, int(rng.integers(1, 6))))
    elif kind == "odd_id":  # ids of another width, and beyond ASCII: the bytes array widens
        new = add_cases(session, rng, 1)[0]
        cut = int(rng.integers(1, 8))
        # 32 characters and 33 bytes (wider than every uuid), or a short one.
        odd = new[:cut] + "é" + (new[cut + 1 :] if rng.random() < 0.5 else str(cut))
        session.execute(update(Case).where(Case.id == new).values(id=odd))
        bump(session, [odd])
    elif kind == "wide":  # a case outside the range: the scaling changes, the old tree cannot serve
        bump(session, add_cases(session, rng, 1, wide=True))
    elif kind == "replace":  # new features (as when a case is re-extracted from another spec)
        for cid in pick:
            session.execute(
                update(Case).where(Case.id == cid).values(features=extract(random_spec(rng)))
            )
        bump(session, pick)
    elif kind == "retest":  # nothing the matcher holds changes: the arrays are kept as they are
        for cid in pick:
            session.execute(update(Case).where(Case.id == cid).values(score=0.7, restarts=4))
        bump(session, pick)
    elif kind == "algo":
        for cid in pick:
            session.execute(update(Case).where(Case.id == cid).values(algorithm="qmix"))
        bump(session, pick)
    elif kind == "stale":  # an older feature version: the matcher re-extracts from the spec
        for cid in pick:
            session.execute(
                update(Case)
                .where(Case.id == cid)
                .values(feature_version=FEATURE_VERSION - 1, features={n: 0.0 for n in FEATURES})
            )
        bump(session, pick)
    elif kind == "quarantine":  # through curation, as an operator would
        for case in session.scalars(select(Case).where(Case.id.in_(pick))):
            if case.status == "active":
                curation.set_status(session, case, status="quarantined", actor="t", reason="t")
        bump(session, [])  # at least one change, even if every pick was quarantined already
    elif kind == "restore":
        held = session.scalars(select(Case).where(Case.status == "quarantined").limit(2)).all()
        for case in held:
            curation.set_status(session, case, status="active", actor="t", reason="t")
        bump(session, [])
    else:
        session.execute(delete(CaseResult).where(CaseResult.case_id.in_(pick)))
        session.execute(delete(CaseEvent).where(CaseEvent.case_id.in_(pick)))
        session.execute(delete(Case).where(Case.id.in_(pick)))
        bump(session, pick)
    session.flush()


def queries(snap: matcher.Snapshot, rng: np.random.Generator) -> Iterator[dict[str, float]]:
    for _ in range(12):  # inside the range: the tree's path
        row = snap.matrix[int(rng.integers(0, len(snap)))]
        q = np.clip(row + rng.normal(scale=0.05, size=len(FEATURES)), snap.lo, snap.hi)
        yield dict(zip(FEATURES, q))
    for _ in range(4):  # outside it: the full pass
        yield dict(zip(FEATURES, snap.hi + rng.uniform(0.1, 2.0, size=len(FEATURES))))


def answers(
    snap: matcher.Snapshot, q: dict[str, float], exclude: set[str]
) -> tuple[list[tuple[int, str]], list[float]]:
    rows, distances = [], []
    for algorithms in (None, ["crl_cbam"], ["crl_cbam", "mappo", "qmix"]):
        for found in (
            matcher.nearest(snap, q, 5, algorithms=algorithms),
            matcher.nearest(snap, q, 1, algorithms=algorithms, exclude=exclude),
        ):
            rows += [(m.index, m.case_id) for m in found] + [(-1, "")]
            distances += [m.distance for m in found]
    return rows, distances


def assert_same(snap: matcher.Snapshot, session: Session, rng: np.random.Generator) -> None:
    fresh = matcher.load(session, snap.token, snap.version)
    assert (snap.version, snap.token) == state(session)
    assert list(snap.ids) == list(fresh.ids)
    assert snap.algorithms == fresh.algorithms
    assert np.array_equal(snap.codes, fresh.codes)
    assert np.array_equal(snap.matrix, fresh.matrix)
    assert np.array_equal(snap.lo, fresh.lo) and np.array_equal(snap.hi, fresh.hi)
    assert np.array_equal(snap.scale, fresh.scale)
    assert np.array_equal(snap.at_lo, fresh.at_lo) and np.array_equal(snap.at_hi, fresh.at_hi)
    for q in queries(fresh, rng):
        exclude = {fresh.case_id(int(rng.integers(0, len(fresh))))}
        (rows, dist), (want_rows, want_dist) = answers(snap, q, exclude), answers(fresh, q, exclude)
        assert rows == want_rows
        assert dist == pytest.approx(want_dist, rel=1e-12, abs=1e-15)


def rounds(session: Session, rng: np.random.Generator, n: int, commit: bool = False) -> None:
    """Random changes, each followed by an incremental update that must equal a full reload, both
    before its tree is rebuilt (old tree plus changed rows, or the full pass) and after."""
    matcher.snapshot(session)
    for _ in range(n):
        for _ in range(int(rng.integers(1, 3))):  # one or two changes between selections
            change(session, rng)
            if commit:
                session.commit()
        before = dict(matcher.counts)
        snap = matcher.snapshot(session)
        assert matcher.counts["incremental"] == before["incremental"] + 1
        assert matcher.counts["full"] == before["full"]
        assert_same(snap, session, rng)
        settle()
        settled = matcher.snapshot(session)
        assert settled.tree is not None and settled.tree_ids is None
        assert_same(settled, session, rng)


def test_incremental_updates_equal_a_full_reload_on_postgres(lib: Any) -> None:
    rng = np.random.default_rng(13)
    add_cases(lib, rng, 300)
    bump(lib)  # not itemised: a full reload
    before = matcher.counts["full"]
    snap = matcher.snapshot(lib)
    assert matcher.counts["full"] == before + 1 and snap.tree is not None
    rounds(lib, rng, 25)


def test_incremental_updates_equal_a_full_reload_on_sqlite(tmp_path: Any) -> None:
    url = f"sqlite:///{tmp_path / 'lib.sqlite3'}"
    migrate_database(url)
    rng = np.random.default_rng(5)
    with Session(engine_for(url)) as session:
        add_cases(session, rng, 250)
        bump(session)
        session.commit()
        rounds(session, rng, 15, commit=True)
    engine_for(url).dispose()


def test_the_patched_tree_serves_until_the_new_one_is_built(lib: Any) -> None:
    rng = np.random.default_rng(2)
    add_cases(lib, rng, 200)
    bump(lib)
    old = matcher.snapshot(lib)
    # Changes inside the library's range: three new cases, one replaced, one quarantined.
    # (rows that are no feature's only minimum or maximum, so the range and the scaling stay)
    at_lo, at_hi = old.matrix == old.lo, old.matrix == old.hi
    alone = (at_lo & (at_lo.sum(axis=0) == 1)) | (at_hi & (at_hi.sum(axis=0) == 1))
    inner = np.flatnonzero(~alone.any(axis=1))
    assert len(inner) >= 2
    ids = add_cases(lib, rng, 3)
    for cid in [*ids, old.case_id(inner[0])]:
        middle = old.lo + (old.hi - old.lo) * rng.uniform(0.3, 0.7, size=len(FEATURES))
        lib.execute(update(Case).where(Case.id == cid).values(features=dict(zip(FEATURES, middle))))
    gone = old.case_id(inner[1])
    lib.execute(update(Case).where(Case.id == gone).values(status="quarantined"))
    bump(lib, [*ids, old.case_id(inner[0]), gone])
    new = matcher.advance(lib, old)  # not through snapshot(): no tree is rebuilt behind it
    assert new is not None and new.version == old.version + 1 and len(new) == len(old) + 2
    assert new.tree is old.tree and new.tree_ids is not None
    assert len(new.extra) == 4 and len(new.stale) == 5
    assert_same(new, lib, rng)


def test_a_matrix_seen_inside_a_rolled_back_transaction_is_reloaded(lib: Any) -> None:
    rng = np.random.default_rng(4)
    add_cases(lib, rng, 120)
    bump(lib)
    matcher.snapshot(lib)
    nested = lib.begin_nested()
    bump(lib, add_cases(lib, rng, 2))
    inside = matcher.snapshot(lib)  # sees the uncommitted rows
    nested.rollback()
    before = matcher.counts["full"]
    after = matcher.snapshot(lib)
    assert matcher.counts["full"] == before + 1 and len(after) == len(inside) - 2
    assert_same(after, lib, rng)
    # A committed change that reuses the rolled-back version number is told apart by its token.
    matcher.snapshot(lib)
    nested = lib.begin_nested()
    bump(lib, add_cases(lib, rng, 1))
    matcher.snapshot(lib)
    nested.rollback()
    bump(lib, add_cases(lib, rng, 1))
    bump(lib, add_cases(lib, rng, 1))
    before = matcher.counts["full"]
    assert_same(matcher.snapshot(lib), lib, rng)
    assert matcher.counts["full"] == before + 1


def test_a_change_the_log_cannot_cover_is_a_full_reload(lib: Any) -> None:
    rng = np.random.default_rng(6)
    add_cases(lib, rng, 100)
    bump(lib)
    matcher.snapshot(lib)
    bump(lib)  # not itemised
    before = matcher.counts["full"]
    assert_same(matcher.snapshot(lib), lib, rng)
    assert matcher.counts["full"] == before + 1
    snap = matcher.snapshot(lib)
    bump(lib, add_cases(lib, rng, 1))
    lib.execute(delete(LibraryChange).where(LibraryChange.version <= snap.version))  # pruned
    assert_same(matcher.snapshot(lib), lib, rng)
    assert matcher.counts["full"] == before + 2


def test_the_log_is_pruned(lib: Any) -> None:
    version = lib.scalar(select(LibraryState.version))
    lib.execute(update(LibraryState).values(version=100 * (version // 100 + 1) + KEEP_CHANGES - 1))
    bump(lib, [])  # a multiple of 100: rows more than KEEP_CHANGES versions old go
    low = lib.scalar(select(LibraryChange.version).order_by(LibraryChange.version).limit(1))
    assert low is None or low > lib.scalar(select(LibraryState.version)) - KEEP_CHANGES


def last_change(session: Session) -> list[str] | None:
    return session.scalar(
        select(LibraryChange.case_ids).order_by(LibraryChange.version.desc()).limit(1)
    )


def test_every_writer_itemises_the_cases_it_changed(lib: Any) -> None:
    first = file(lib, FORMATION, mean=0.5)  # a new case
    assert last_change(lib) == [first.case_id]
    file(lib, FORMATION, mean=0.9, hp={"lr": 2e-4})  # a challenger for the same case
    assert last_change(lib) == [first.case_id]
    case = lib.get(Case, first.case_id)
    curation.set_status(lib, case, status="quarantined", actor="test", reason="test")
    assert last_change(lib) == [case.id]
    exported = list(exchange.export_lines(lib))
    other = exported[1:]
    for line in other:  # the same export into an empty library: new cases, new ids
        rec = json.loads(line)
        lib.execute(delete(CaseResult).where(CaseResult.case_id == rec["case"]["id"]))
        lib.execute(delete(CaseEvent).where(CaseEvent.case_id == rec["case"]["id"]))
        lib.execute(delete(Case).where(Case.id == rec["case"]["id"]))
    counts = exchange.import_lines(lib, exported, actor="test", source="test")
    assert counts["imported"] == 1
    assert last_change(lib) == list(lib.scalars(select(Case.id)))


def test_concurrent_changes_commit_their_versions_in_order() -> None:
    """Two writers at once on PostgreSQL: the second one's version is taken only after the first
    commits (library_state's row lock), so a matcher reading the log never skips a change."""
    import threading

    from tests.conftest import create_database, drop_database

    name = f"cogrl_matcher_{new_id()[:8]}"
    url = create_database(name)
    try:
        migrate_database(url)
        engine = engine_for(url)
        rng = np.random.default_rng(8)
        with Session(engine) as s:
            add_cases(s, rng, 80)
            bump(s)
            s.commit()
            base = matcher.snapshot(s)
        first, second = Session(engine), Session(engine)
        one = add_cases(first, rng, 1)
        bump(first, one)  # holds the row lock until it commits
        two = add_cases(second, rng, 1)
        done = threading.Event()

        def write() -> None:
            bump(second, two)  # waits for the first writer
            second.commit()
            done.set()

        thread = threading.Thread(target=write)
        thread.start()
        assert not done.wait(0.5)  # blocked behind the first writer's lock
        first.commit()
        thread.join(10)
        assert done.is_set()
        with Session(engine) as s:
            log = s.execute(
                select(LibraryChange.version, LibraryChange.case_ids)
                .where(LibraryChange.version > base.version)
                .order_by(LibraryChange.version)
            ).all()
            assert [tuple(r) for r in log] == [(base.version + 1, one), (base.version + 2, two)]
            before = matcher.counts["incremental"]
            snap = matcher.snapshot(s)
            assert matcher.counts["incremental"] == before + 1
            assert snap.version == base.version + 2 and set(one + two) <= {
                snap.case_id(i) for i in range(len(snap))
            }
            assert_same(snap, s, rng)
        first.close()
        second.close()
    finally:
        engine_for(url).dispose()
        drop_database(name)


def test_past_stale_max_changes_the_full_pass_serves(lib: Any, monkeypatch: Any) -> None:
    rng = np.random.default_rng(9)
    add_cases(lib, rng, 150)
    bump(lib)
    old = matcher.snapshot(lib)
    monkeypatch.setattr(matcher, "STALE_MAX", 3)
    inside = old.lo + (old.hi - old.lo) / 2
    ids = add_cases(lib, rng, 4)
    for cid in ids:  # inside the range, so only the count of changes drops the tree
        lib.execute(update(Case).where(Case.id == cid).values(features=dict(zip(FEATURES, inside))))
    bump(lib, ids)
    new = matcher.advance(lib, old)
    assert (
        new is not None
        and new.tree is None
        and not new.stale
        and np.array_equal(new.scale, old.scale)
    )
    assert_same(new, lib, rng)


def test_a_change_that_moves_no_row_copies_nothing(lib: Any) -> None:
    rng = np.random.default_rng(10)
    add_cases(lib, rng, 120)
    bump(lib)
    old = matcher.snapshot(lib)
    cid = old.case_id(7)
    lib.execute(update(Case).where(Case.id == cid).values(score=0.9))  # a new incumbent's score
    bump(lib, [cid])
    new = matcher.advance(lib, old)
    assert new is not None and new.matrix is old.matrix and new.ids is old.ids
    assert new.tree is old.tree and new.version == old.version + 1
    assert_same(new, lib, rng)
    lib.execute(update(Case).where(Case.id == cid).values(algorithm="qmix"))  # another algorithm
    bump(lib, [cid])
    newer = matcher.advance(lib, new)
    assert newer is not None and newer.matrix is old.matrix and "qmix" in newer.algorithms
    assert_same(newer, lib, rng)


def test_a_change_that_moves_the_range_keeps_the_tree_under_a_bound(lib: Any) -> None:
    rng = np.random.default_rng(11)
    add_cases(lib, rng, 300)
    bump(lib)
    old = matcher.snapshot(lib)
    for widen, kept in ((1.2, True), (3.0, False)):  # each span x1.2: weights x0.83; x3: x0.33
        base = matcher.snapshot(lib)
        cid = add_cases(lib, rng, 1)[0]
        far = base.lo - (widen - 1) * (base.hi - base.lo)
        lib.execute(update(Case).where(Case.id == cid).values(features=dict(zip(FEATURES, far))))
        bump(lib, [cid])
        new = matcher.advance(lib, base)
        assert new is not None and not np.array_equal(new.scale, base.scale)
        assert (new.tree is base.tree and new.tree_scale is not None) == kept
        for _ in range(3):  # many queries on this snapshot: the ball query is exact
            assert_same(new, lib, rng)
        with matcher._lock:
            matcher._cache[str(lib.get_bind().engine.url)] = new
    assert old.tree is not None


def test_ties_at_the_kth_distance_go_to_the_smallest_case_id(lib: Any) -> None:
    """Equal rows tied at the boundary: the answer is the same whatever order the rows sit in,
    the smallest case ids first (the full pass once kept an arbitrary one of them)."""
    rng = np.random.default_rng(11)
    add_cases(lib, rng, 40)
    snap0 = matcher.snapshot(lib)
    inside = snap0.lo + (snap0.hi - snap0.lo) / 2
    ids = add_cases(lib, rng, 60)  # many equal rows, so a partial sort reorders them
    for cid in ids:
        lib.execute(update(Case).where(Case.id == cid).values(features=dict(zip(FEATURES, inside))))
    bump(lib)
    snap = matcher.snapshot(lib)
    query = dict(zip(FEATURES, inside))
    for k in (1, 2, 4, 7):
        found = matcher.nearest(snap, query, k)
        assert [m.case_id for m in found] == sorted(ids)[:k]
        assert all(m.distance == 0.0 for m in found)


def test_equal_rows_are_equally_far_wherever_they_sit(lib: Any) -> None:
    """Equal rows at a distance other than 0 tie exactly, in the tree's path and the full pass
    alike, whatever their row: a BLAS matrix-vector product once rounded the rows of its unrolled
    tail an ulp apart from the rest, so the tie-break by case id depended on the row's place."""
    rng = np.random.default_rng(12)
    for _ in range(10):  # the tail's rounding shows for some values and not others
        row, q, scale = rng.random((3, len(FEATURES)))
        for n in range(1, 260):
            assert len(set(matrix.l1(np.tile(row, (n, 1)), q, scale).tolist())) == 1
    add_cases(lib, rng, 150)
    snap0 = matcher.snapshot(lib)
    inside = snap0.lo + (snap0.hi - snap0.lo) / 2
    ids = add_cases(lib, rng, 4)
    for cid in ids:
        lib.execute(update(Case).where(Case.id == cid).values(features=dict(zip(FEATURES, inside))))
    bump(lib)
    snap = matcher.snapshot(lib)
    off = dict(zip(FEATURES, inside + (snap.hi - snap.lo) * 0.013))  # near the four, not on them
    no_tree = dataclasses.replace(snap, tree=None)
    for s in (snap, no_tree):
        found = matcher.nearest(s, off, 4)
        assert [m.case_id for m in found] == sorted(ids)
        assert len({m.distance for m in found}) == 1


def test_a_change_is_spliced_into_buffers_written_in_the_background(lib: Any) -> None:
    # A fresh array pays its page faults on first write, inside the request that copies into it;
    # the builder writes the next change's buffers beforehand (docs/benchmarks.md).
    rng = np.random.default_rng(12)
    add_cases(lib, rng, 200)
    bump(lib)
    key = str(lib.get_bind().engine.url)
    old = matcher.snapshot(lib)
    settle()
    spare = matcher._spares[key]
    assert len(spare["matrix"]) == len(old) + matcher.SPARE_ROWS
    bump(lib, add_cases(lib, rng, 2))
    new = matcher.snapshot(lib)
    assert np.shares_memory(new.matrix, spare["matrix"]) and np.shares_memory(new.ids, spare["ids"])
    assert np.shares_memory(new.codes, spare["codes"])
    assert key not in matcher._spares or matcher._spares[key] is not spare  # taken, not shared
    assert_same(new, lib, rng)
    settle()
    again = matcher._spares[key]
    assert not np.shares_memory(again["matrix"], new.matrix)
    # A change that moves no row copies nothing, and leaves the buffers for the next one.
    cid = new.case_id(3)
    lib.execute(update(Case).where(Case.id == cid).values(score=0.5))
    bump(lib, [cid])
    same = matcher.snapshot(lib)
    assert same.matrix is new.matrix and matcher._spares[key] is again
    assert_same(same, lib, rng)


def test_a_buffer_that_does_not_fit_is_not_written() -> None:
    old = np.arange(12.0).reshape(6, 2)
    removed, place, new = np.array([1]), np.array([4]), np.array([[9.0, 9.0]])
    want = matrix.splice(old, removed, place, new)
    assert want.tolist() == [[0, 1], [4, 5], [6, 7], [9, 9], [8, 9], [10, 11]]
    roomy = np.zeros((8, 2))
    got = matrix.splice(old, removed, place, new, roomy)
    assert np.array_equal(got, want) and np.shares_memory(got, roomy)
    for wrong in (np.zeros((5, 2)), np.zeros((8, 3)), np.zeros((8, 2), np.float32)):
        got = matrix.splice(old, removed, place, new, wrong)
        assert np.array_equal(got, want) and not np.shares_memory(got, wrong)
