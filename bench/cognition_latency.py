"""Selection latency: p50 and p99 of `POST /v1/recommendations` against a real API process with 1k,
10k and 100k synthetic cases bulk-inserted into a PostgreSQL bench database (created, then dropped)."""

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


def insert_cases(url: str, count: int, start: int, rng: np.random.Generator) -> None:
    """Bulk-insert specs and their cases (Core executemany in chunks), then bump the library once."""
    from sqlalchemy import Table, insert

    from app.cognition.features import FEATURE_VERSION, extract
    from app.cognition.library import bump
    from app.cognition.scoring import Score
    from app.db import engine_for, utcnow
    from app.models import Case, Spec, new_id
    from app.specs import canonical, spec_hash

    engine = engine_for(url)
    now = utcnow()
    done = 0
    while done < count:
        batch = synthetic_specs(min(CHUNK, count - done), start + done * 10, rng)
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
                    "status": "quarantined" if rng.random() < 0.02 else "active",
                    "created_at": now,
                    "updated_at": now,
                    "improved_at": now,
                }
            )
        with engine.begin() as conn:
            # Declarative's stubs type __table__ as a FromClause; a mapped class's is its Table.
            conn.execute(insert(cast(Table, Spec.__table__)), specs)
            conn.execute(insert(cast(Table, Case.__table__)), cases)
        done += len(batch)
    from sqlalchemy.orm import Session

    with Session(engine) as session, session.begin():
        bump(session)


def matcher_times(url: str, count: int) -> list[float]:
    """The matcher's own share of a request (nearest cases in the in-process matrix), in this process."""
    from sqlalchemy.orm import Session

    from app import specs
    from app.cognition import matcher
    from app.cognition.features import extract
    from app.db import engine_for
    from app.schemas import RecommendationIn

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
    pg_server: str, sizes: tuple[int, ...], requests: int, say: Callable[[str], None]
) -> list[dict[str, Any]]:
    import httpx

    from app.db import migrate_database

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
            times = []
            for i in range(requests):
                t = time.perf_counter()
                r = client.post("/v1/recommendations", json=QUERIES[i % len(QUERIES)])
                times.append(1000 * (time.perf_counter() - t))
                assert r.status_code == 200 and r.json()["library_size"] > 0.9 * size, r.text
            times.sort()
            match = matcher_times(url, requests)
            rows.append(
                {
                    "cases": size,
                    "requests": requests,
                    "p50_ms": statistics.median(times),
                    "p99_ms": times[int(0.99 * (len(times) - 1))],
                    "max_ms": times[-1],
                    "first_after_change_ms": refresh_ms,
                    "match_p50_ms": statistics.median(match),
                    "match_p99_ms": match[int(0.99 * (len(match) - 1))],
                    "load_1min": os.getloadavg()[0],
                }
            )
            say(
                f"  {size} cases: p50 {rows[-1]['p50_ms']:.1f} ms, p99 {rows[-1]['p99_ms']:.1f} ms, "
                f"first request after the change (matrix reload) {refresh_ms:.0f} ms"
            )
        client.close()
        return rows
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(30)
        from app.db import engine_for

        engine_for(url).dispose()
        drop_database(pg_server, name)
