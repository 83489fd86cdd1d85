"""Selection latency: p50 and p99 of `POST /v1/recommendations` against a real API process with 1k,
10k and 100k synthetic cases bulk-inserted into a PostgreSQL bench database (created, then dropped).

At the largest size it then changes the library as self-learning and curation do (a new case, a
replaced choice, a quarantine, a restore: one committed change at a time, itemised, so the API's
matcher updates incrementally) and times the requests that follow each change, while the k-d tree
is rebuilt behind them. With `load=True` (`python -m bench.cognition_latency --load`) it repeats
the steady requests and the changes with two busy processes on the two cores.

`python -m bench.cognition_latency [--load] [--sizes 1000,100000] [--write]` runs this part alone
and prints its rows (`--write`: into docs/benchmarks.md); `make bench-cognition` runs it after the
transfer and self-learning benches.
"""

from __future__ import annotations

import os
import socket
import statistics
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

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


def server_url(pg_server: str) -> str:
    return pg_server.replace("+psycopg", "") + "/postgres"


def create_database(pg_server: str, name: str) -> str:
    import psycopg

    with psycopg.connect(server_url(pg_server), autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{pg_server}/{name}"


def drop_database(pg_server: str, name: str) -> None:
    import psycopg

    with psycopg.connect(server_url(pg_server), autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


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
            t = time.perf_counter()
            r = client.post("/v1/recommendations", json=QUERIES[(i + j) % len(QUERIES)])
            took = 1000 * (time.perf_counter() - t)
            (first if j == 0 else rest).append(took)
            assert r.status_code == 200, r.text
            timed = parse(r.headers.get("server-timing", ""))
            if j == 0:
                phases.append(timed)
            if took > slowest[0]:
                slowest = (took, {"kind": kinds[-1], "request": j, "phases_ms": timed})
        time.sleep(0.2)  # changes some time apart, as a cycle files them; the tree catches up
    every = sorted(first + rest)
    # The slowest first request per kind of change (which change the tail comes from), and its
    # Server-Timing (`total`: the server's share of it).
    worst: dict[str, tuple[float, dict[str, float]]] = {}
    for f, kind, p in zip(first, kinds, phases, strict=True):
        if kind not in worst or f > worst[kind][0]:
            worst[kind] = (f, p)
    return {
        "changes": changes,
        "after": after,
        "first_p50_ms": statistics.median(first),
        "first_max_ms": max(first),
        "first_max_by_kind_ms": {k: round(f, 1) for k, (f, _) in worst.items()},
        "first_slowest_phases_ms": {k: p for k, (_, p) in worst.items()},
        "first_server_p50_ms": statistics.median(p.get("total", 0.0) for p in phases),
        # which change and which of the requests after it (0: the first), and its Server-Timing
        "slowest": {"ms": round(slowest[0], 1), **slowest[1]},
        "p99_ms": every[int(0.99 * (len(every) - 1))],
        "max_ms": every[-1],
        "load_1min": os.getloadavg()[0],
    }


def steady(client: Any, requests: int, size: int) -> dict[str, Any]:
    times = []
    for i in range(requests):
        t = time.perf_counter()
        r = client.post("/v1/recommendations", json=QUERIES[i % len(QUERIES)])
        times.append(1000 * (time.perf_counter() - t))
        assert r.status_code == 200 and r.json()["library_size"] > 0.9 * size, r.text
    times.sort()
    return {
        "requests": requests,
        "p50_ms": statistics.median(times),
        "p99_ms": times[int(0.99 * (len(times) - 1))],
        "max_ms": times[-1],
        "load_1min": os.getloadavg()[0],
    }


def matcher_times(url: str, count: int) -> list[float]:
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
    out = []
    for i in range(count):
        t = time.perf_counter()
        matcher.nearest(snap, queries[i % len(queries)], 5, algorithms=["crl_cbam"])
        out.append(1000 * (time.perf_counter() - t))
    return sorted(out)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def latency(
    pg_server: str,
    sizes: tuple[int, ...],
    requests: int,
    say: Callable[[str], None],
    *,
    load: bool = False,
) -> list[dict[str, Any]]:
    import httpx

    from app.migrate import migrate_database

    name = f"cogrl_bench_latency_{uuid.uuid4().hex[:8]}"
    url = create_database(pg_server, name)
    proc = None
    try:
        migrate_database(url)
        port = free_port()
        env = dict(
            os.environ,
            DATABASE_URL=url,
            PORT=str(port),
            COGRL_PROFILE="development",
            BROKER_URL="memory://",
        )
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "app.main:app",
                "--port",
                str(port),
                "--log-level",
                "warning",
            ],
            cwd=ROOT,
            env=env,
        )
        base = f"http://127.0.0.1:{port}"
        client = httpx.Client(base_url=base, timeout=60)
        for _ in range(300):
            try:
                if client.get("/healthz").status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        for q in (
            QUERIES
        ):  # the process's own first requests (imports, connections) are not the matcher's
            client.post("/v1/recommendations", json=q)
        rng = np.random.default_rng(7)
        rows, inserted = [], 0
        for size in sizes:
            t0 = time.perf_counter()
            insert_cases(url, size - inserted, inserted * 10, rng)
            say(f"  {size} cases inserted in {time.perf_counter() - t0:.1f} s")
            inserted = size
            t0 = time.perf_counter()
            first = client.post("/v1/recommendations", json=QUERIES[0])
            refresh_ms = 1000 * (time.perf_counter() - t0)
            assert first.status_code == 200, first.text
            row = steady(client, requests, size)
            match = matcher_times(url, requests)
            rows.append(
                {
                    "cases": size,
                    **row,
                    "first_after_change_ms": refresh_ms,
                    "match_p50_ms": statistics.median(match),
                    "match_p99_ms": match[int(0.99 * (len(match) - 1))],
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
            proc.terminate()
            proc.wait(30)
        from app.db import engine_for

        engine_for(url).dispose()
        drop_database(pg_server, name)


def main() -> None:
    import json

    sizes: tuple[int, ...] = (1_000, 10_000, 100_000)
    if "--sizes" in sys.argv:
        sizes = tuple(int(x) for x in sys.argv[sys.argv.index("--sizes") + 1].split(","))
    pg = os.environ.get("COGRL_BENCH_PG", "postgresql+psycopg://postgres@127.0.0.1:5432")
    say(f"load average before: {os.getloadavg()}")
    rows = latency(pg, sizes, 400, say, load="--load" in sys.argv)
    out = ROOT / "bench" / "out" / "cognition_latency.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=1))
    say(f"load average after: {os.getloadavg()}; rows in {out}")
    from bench.cognition_report import latency_lines, write_report

    if "--write" in sys.argv:  # the bench-cognition section of docs/benchmarks.md
        write_report(rows)
    else:
        print("\n".join(latency_lines(rows)))


def say(msg: str) -> None:
    print(time.strftime("%H:%M:%S"), msg, flush=True)


if __name__ == "__main__":
    main()
