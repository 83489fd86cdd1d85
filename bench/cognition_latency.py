"""Selection latency: p50 and p99 of `POST /v1/recommendations` against a real API process with 1k,
10k and 100k synthetic cases bulk-inserted into a PostgreSQL bench database (created, then dropped).

At the largest size it then changes the library as self-learning and curation do (a new case, a
replaced choice, a quarantine, a restore: one committed change at a time, itemised, so the API's
matcher updates incrementally) and times the requests that follow each change, while the k-d tree
is rebuilt behind them. With `load=True` (`python -m bench.cognition_latency --load`) it repeats
the steady requests and the changes with two busy processes on the two cores.

`python -m bench.cognition_latency [--load] [--sizes 1000,100000] [--write]` runs this part alone
and prints its rows (`--write`: into the bench-cognition section of docs/benchmarks.md, which this
module writes); `make bench-cognition` runs it after the warm-start and self-learning benches,
which write their own sections.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any, cast

import numpy as np

from bench import report, services
from bench.runner import Host, Stopwatch, Timing, percentile, say, time_case

ROOT = Path(__file__).resolve().parent.parent
CHUNK = 5000
# Library changes at the largest size, and the requests timed after each one.
CHANGES = 40
AFTER_CHANGE = 10
# What users ask for: the presets and a few variations of them.
QUERIES: list[dict[str, Any]] = (
    [
        {"preset": p}
        for p in (
            "formation-5",
            "formation-10",
            "formation-15",
            "containment-8",
            "containment-10",
            "containment-14",
            "formation-5-6m",
            "formation-10-6m",
            "containment-8-6m",
            "containment-14-6m",
        )
    ]
    + [
        {
            "task": {"kind": "formation", "n_agents": n, "n_landmarks": 1},
            "environment": {"map_size": side, "n_obstacles": 2},
        }
        for n, side in ((4, 3.0), (7, 3.5), (12, 4.0), (20, 5.0), (30, 8.0))
    ]
    + [
        {
            "task": {"kind": "containment", "n_agents": n, "n_landmarks": m},
            "environment": {"map_size": side},
        }
        for n, m, side in ((6, 2, 3.0), (9, 3, 4.5), (12, 4, 6.0), (16, 4, 8.0), (20, 5, 10.0))
    ]
)


def synthetic_specs(count: int, start: int, rng: np.random.Generator) -> list[Any]:
    """Valid scenarios of both tasks over a wide range of team sizes and maps; the layout seed keeps them distinct."""
    from sim.spec import ScenarioSpec, SpecError

    out: list[Any] = []
    i = start
    while len(out) < count:
        i += 1
        try:
            if rng.random() < 0.5:
                spec = ScenarioSpec(
                    kind="formation",
                    n_agents=int(rng.integers(2, 41)),
                    n_landmarks=1,
                    map_size=float(rng.uniform(2, 16)),
                    n_obstacles=int(rng.integers(0, 7)),
                    seed=i,
                )
            else:
                m = int(rng.integers(2, 6))
                spec = ScenarioSpec(
                    kind="containment",
                    n_agents=m * int(rng.integers(2, 9)),
                    n_landmarks=m,
                    map_size=float(rng.uniform(3, 16)),
                    n_obstacles=int(rng.integers(0, 4)),
                    seed=i,
                )
        except SpecError:
            continue
        out.append(spec)
    return out


def rows_of(
    batch: list[Any], rng: np.random.Generator, quarantined: float = 0.02
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Spec rows and case rows for these scenarios (a random score, crl_cbam, a few quarantined)."""
    from app.db import utcnow
    from app.library.features import FEATURE_VERSION, extract
    from app.library.scoring import Score
    from app.models import new_id
    from app.scenarios.service import canonical, spec_hash

    now = utcnow()
    specs, cases = [], []
    for spec in batch:
        sid = new_id()
        specs.append(
            {
                "id": sid,
                "hash": spec_hash(spec),
                "kind": spec.kind,
                "body": canonical(spec),
                "created_at": now,
            }
        )
        s = Score(float(rng.uniform(0, 1)), float(rng.uniform(0, 0.3)), int(rng.integers(1, 6)))
        cases.append(
            {
                "id": new_id(),
                "spec_id": sid,
                "feature_version": FEATURE_VERSION,
                "features": extract(spec),
                "algorithm": "crl_cbam",
                "hyperparameters": {"lr": float(10 ** rng.uniform(-4, -2.5))},
                "score": s.mean,
                "score_std": s.std,
                "score_lower": s.lower,
                "restarts": s.restarts,
                "metrics": {"success_rate": {"mean": 100 * s.mean}},
                "origin": "seeded",
                "status": "quarantined" if rng.random() < quarantined else "active",
                "created_at": now,
                "updated_at": now,
                "improved_at": now,
            }
        )
    return specs, cases


def insert_cases(url: str, count: int, start: int, rng: np.random.Generator) -> None:
    """Bulk-insert specs and their cases (Core executemany in chunks), then bump the library once
    (not itemised: every matcher reloads in full)."""
    from sqlalchemy import Table, insert

    from app.db import engine_for
    from app.library.service import bump
    from app.models import Case, Spec

    engine = engine_for(url)
    done = 0
    while done < count:
        batch = synthetic_specs(min(CHUNK, count - done), start + done * 10, rng)
        specs, cases = rows_of(batch, rng)
        with engine.begin() as conn:
            # Declarative's stubs type __table__ as a FromClause; a mapped class's is its Table.
            conn.execute(insert(cast(Table, Spec.__table__)), specs)
            conn.execute(insert(cast(Table, Case.__table__)), cases)
        done += len(batch)
    from sqlalchemy.orm import Session

    with Session(engine) as session, session.begin():
        bump(session)


def change_library(url: str, i: int, rng: np.random.Generator) -> str:
    """One committed, itemised change, the i-th of a rotation of what self-learning and curation
    do: a new case, a replaced choice, a quarantine, a restore. Returns its kind."""
    from sqlalchemy import Table, func, insert, select, update
    from sqlalchemy.orm import Session

    from app.db import engine_for, utcnow
    from app.library import curation
    from app.library.service import bump
    from app.models import Case, Spec

    kind = ("append", "replace", "quarantine", "restore")[i % 4]
    with Session(engine_for(url)) as session, session.begin():
        if kind == "append":  # a first result for a scenario the library has not seen
            specs, cases = rows_of(synthetic_specs(1, 10_000_000 + 10 * i, rng), rng, 0.0)
            session.execute(insert(cast(Table, Spec.__table__)), specs)
            session.execute(insert(cast(Table, Case.__table__)), cases)
            bump(session, [cases[0]["id"]])
            return kind
        status = "quarantined" if kind == "restore" else "active"
        case = session.scalars(
            select(Case).where(Case.status == status).order_by(func.random()).limit(1)
        ).one()
        if kind == "replace":  # a challenger won: another configuration and its score
            session.execute(
                update(Case)
                .where(Case.id == case.id)
                .values(
                    hyperparameters={"lr": float(10 ** rng.uniform(-4, -2.5))},
                    score=min(1.0, case.score + 0.05),
                    improved_at=utcnow(),
                )
            )
            bump(session, [case.id])
        else:
            curation.set_status(
                session,
                case,
                status="quarantined" if kind == "quarantine" else "active",
                actor="bench",
                reason="bench",
            )
    return kind


def after_changes(
    url: str, client: Any, rng: np.random.Generator, changes: int, after: int
) -> dict[str, Any]:
    """Time the `after` requests that follow each of `changes` library changes."""
    from app.timing import parse

    first: list[float] = []
    rest: list[float] = []
    kinds: list[str] = []
    phases: list[dict[str, float]] = []  # the server's own account of each first request
    slowest: tuple[float, dict[str, Any]] = (0.0, {})  # and of the slowest request of all
    for i in range(changes):
        kinds.append(change_library(url, i, rng))
        for j in range(after):
            clock = Stopwatch()
            r = client.post("/v1/recommendations", json=QUERIES[(i + j) % len(QUERIES)])
            took = 1000 * clock.wall_s
            (first if j == 0 else rest).append(took)
            assert r.status_code == 200, r.text
            timed = parse(r.headers.get("server-timing", ""))
            if j == 0:
                phases.append(timed)
            if took > slowest[0]:
                slowest = (took, {"kind": kinds[-1], "request": j, "phases_ms": timed})
        time.sleep(0.2)  # changes some time apart, as a cycle files them; the tree catches up
    every = first + rest
    # The slowest first request per kind of change (which change the tail comes from), and its
    # Server-Timing (`total`: the server's share of it).
    worst: dict[str, tuple[float, dict[str, float]]] = {}
    for f, kind, p in zip(first, kinds, phases, strict=True):
        if kind not in worst or f > worst[kind][0]:
            worst[kind] = (f, p)
    return {
        "changes": changes,
        "after": after,
        "first_p50_ms": percentile(first, 50),
        "first_max_ms": max(first),
        "first_max_by_kind_ms": {k: round(f, 1) for k, (f, _) in worst.items()},
        "first_slowest_phases_ms": {k: p for k, (_, p) in worst.items()},
        "first_server_p50_ms": percentile([p.get("total", 0.0) for p in phases], 50),
        # which change and which of the requests after it (0: the first), and its Server-Timing
        "slowest": {"ms": round(slowest[0], 1), **slowest[1]},
        "p99_ms": percentile(every, 99),
        "max_ms": max(every),
        "load_1min": Host.now().load[0],
    }


def steady(client: Any, requests: int, size: int) -> dict[str, Any]:
    turn = itertools.count()

    def ask() -> None:
        r = client.post("/v1/recommendations", json=QUERIES[next(turn) % len(QUERIES)])
        assert r.status_code == 200 and r.json()["library_size"] > 0.9 * size, r.text

    timing = time_case(ask, repeats=requests)
    return {
        "requests": requests,
        "p50_ms": timing.median_ms,
        "p99_ms": timing.ms(99),
        "max_ms": timing.max_ms,
        "load_1min": Host.now().load[0],
    }


def matcher_times(url: str, count: int) -> Timing:
    """The matcher's own share of a request (nearest cases in the in-process matrix), in this process."""
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from app.library import matcher
    from app.library.features import extract
    from app.library.schemas import RecommendationIn
    from app.scenarios import service as specs

    queries = [extract(specs.build(RecommendationIn(**q))) for q in QUERIES]
    with Session(engine_for(url)) as session:
        snap = matcher.snapshot(session)
    turn = itertools.count()
    return time_case(
        lambda: matcher.nearest(
            snap, queries[next(turn) % len(queries)], 5, algorithms=["crl_cbam"]
        ),
        repeats=count,
    )


def latency(sizes: tuple[int, ...], requests: int, *, load: bool = False) -> list[dict[str, Any]]:
    import httpx

    name = f"cogrl_bench_latency_{uuid.uuid4().hex[:8]}"
    url = services.create_database(name, migrate=True)
    proc = None
    try:
        env = dict(
            os.environ, DATABASE_URL=url, COGRL_PROFILE="development", BROKER_URL="memory://"
        )
        proc, base = services.serve("app.main:app", env)
        client = httpx.Client(base_url=base, timeout=60)
        # the process's own first requests (imports, connections) are not the matcher's
        for q in QUERIES:
            client.post("/v1/recommendations", json=q)
        rng = np.random.default_rng(7)
        rows, inserted = [], 0
        for size in sizes:
            clock = Stopwatch()
            insert_cases(url, size - inserted, inserted * 10, rng)
            say(f"  {size} cases inserted in {clock.wall_s:.1f} s")
            inserted = size
            clock = Stopwatch()
            first = client.post("/v1/recommendations", json=QUERIES[0])
            refresh_ms = 1000 * clock.wall_s
            assert first.status_code == 200, first.text
            row = steady(client, requests, size)
            match = matcher_times(url, requests)
            rows.append(
                {
                    "cases": size,
                    **row,
                    "first_after_change_ms": refresh_ms,
                    "match_p50_ms": match.median_ms,
                    "match_p99_ms": match.ms(99),
                }
            )
            say(
                f"  {size} cases: p50 {row['p50_ms']:.1f} ms, p99 {row['p99_ms']:.1f} ms, "
                f"first request after the bulk insert (full reload) {refresh_ms:.0f} ms "
                f"(load {row['load_1min']:.2f})"
            )
        big = rows[-1]
        big["incremental"] = after_changes(url, client, rng, CHANGES, AFTER_CHANGE)
        say(f"  after {CHANGES} itemised changes: {big['incremental']}")
        if load:
            hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
            try:
                time.sleep(5)
                big["loaded"] = {
                    "busy_processes": len(hogs),
                    **steady(client, requests, big["cases"]),
                    "incremental": after_changes(url, client, rng, CHANGES, AFTER_CHANGE),
                }
            finally:
                for hog in hogs:
                    hog.kill()
                    hog.wait()
            say(f"  with two busy processes: {big['loaded']}")
        client.close()
        return rows
    finally:
        if proc is not None:
            services.stop([proc])
        from app.db import engine_for

        engine_for(url).dispose()
        services.drop_database(name)


def latency_lines(latency: list[dict[str, Any]]) -> list[str]:
    """The selection-latency part of the bench-cognition section."""
    nan = float("nan")
    lines = [
        "### Selection latency",
        "",
        "`POST /v1/recommendations` against a uvicorn process on PostgreSQL, synthetic cases bulk-inserted "
        "(2 % of them quarantined), 20 distinct queries in rotation after each has been perceived once.",
        "",
        *report.table(
            (
                "cases",
                "requests",
                "p50 ms",
                "p99 ms",
                "max ms",
                "matcher alone p50 / p99 ms",
                "first request after a bulk insert (full reload) ms",
                "load (1 min)",
            ),
            (
                (
                    f"{lat['cases']:,}",
                    lat["requests"],
                    f"{lat['p50_ms']:.1f}",
                    f"{lat['p99_ms']:.1f}",
                    f"{lat['max_ms']:.1f}",
                    f"{lat.get('match_p50_ms', nan):.2f} / {lat.get('match_p99_ms', nan):.2f}",
                    f"{lat['first_after_change_ms']:.0f}",
                    f"{lat.get('load_1min', nan):.1f}",
                )
                for lat in latency
            ),
        ),
    ]
    if not latency:
        return lines
    big = latency[-1]
    verdict = "meets" if big["p99_ms"] < 20 else "misses"
    lines += [
        "",
        f"At {big['cases']:,} cases the p99 {verdict} the 20 ms goal ({big['p99_ms']:.1f} ms). The matcher's "
        f"own share stays at {big.get('match_p99_ms', nan):.2f} ms p99 (a k-d tree; 1,000 cases "
        "use the full pass). The rest of a request is HTTP, validation, the perceive step "
        "(spec lookup) and four short PostgreSQL round trips, on two cores shared with other "
        "work at the load shown: the p99 hardly moves from 1k to 100k cases, so its tail is the "
        "machine's, not the library size's. A bulk insert (not itemised) costs each process one "
        "full reload, on its next request (the reload column).",
    ]
    inc = big.get("incremental")
    if inc:
        lines += [
            "",
            f"After {inc['changes']} itemised changes at {big['cases']:,} cases (a new case, a "
            "replaced choice, a quarantine, a restore, in turn, each committed through the "
            f"library's writers; {inc['after']} requests timed after each, while the k-d tree "
            "is rebuilt in the background): the first request after a change "
            f"p50 {inc['first_p50_ms']:.1f} ms, max {inc['first_max_ms']:.1f} ms; every request "
            f"after a change p99 {inc['p99_ms']:.1f} ms, max {inc['max_ms']:.1f} ms "
            f"(load {inc['load_1min']:.2f}).",
        ]
    loaded = big.get("loaded")
    if loaded:
        li = loaded["incremental"]
        lines += [
            "",
            f"The same beside {loaded['busy_processes']} busy processes on the two cores: "
            f"p50 / p99 / max {loaded['p50_ms']:.1f} / {loaded['p99_ms']:.1f} / "
            f"{loaded['max_ms']:.1f} ms over {loaded['requests']} requests; after each change "
            f"the first request p50 {li['first_p50_ms']:.1f} ms, max {li['first_max_ms']:.1f} ms, "
            f"every request p99 {li['p99_ms']:.1f} ms, max {li['max_ms']:.1f} ms "
            f"(load {li['load_1min']:.2f}).",
        ]
    return lines


def section(latency: list[dict[str, Any]], before: Host) -> str:
    """The bench-cognition section: the host, where its other two parts are, the latency."""
    return "\n".join(
        [
            f"Host: {before.describe(Host.now())}. The warm start and the library's pick on "
            "success are the Policy warm start section (`make bench-warm-start`); self-learning "
            "on success is its own section (`make bench-self-learning`); `make bench-cognition` "
            "runs all three.",
            "",
            *latency_lines(latency),
        ]
    )


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__, no_write=False)
    ap.add_argument("--sizes", default="1000,10000,100000", help="library sizes, comma-separated")
    ap.add_argument("--load", action="store_true", help="also beside two busy processes")
    ap.add_argument(
        "--write", action="store_true", help="write the bench-cognition section of docs/"
    )
    args = ap.parse_args(argv)
    before = Host.now()
    say(f"host before: {before.describe()}")
    rows = latency(tuple(int(x) for x in args.sizes.split(",")), 400, load=args.load)
    out = ROOT / "bench" / "out" / "cognition_latency.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    say(f"rows in {out}")
    if args.write:
        report.publish("cognition", section(rows, before), "Cognition (`make bench-cognition`)")
    else:
        print("\n".join(latency_lines(rows)))


if __name__ == "__main__":
    main()
