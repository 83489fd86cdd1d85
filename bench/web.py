"""`make bench-web`: server-side render time of the dashboard's pages at 10,000 cases and 1,000 jobs.

Builds a database of synthetic rows (`populate`: cases with their result histories, jobs with
their restarts, curves, policies and attention maps, self-learning cycles), on PostgreSQL and on
the embedded SQLite, then requests every page in process through the app (TestClient: the time
includes routing, auth, the queries and the template, not a network) and reports the median, the
95th percentile and the worst of N requests per page, and the first request of the case page
(which loads the matcher's matrix once per library change). Writes its section of
docs/benchmarks.md. Tests never assert wall-clock times; this is where they are measured.

    python -m bench.web [--no-write]    (COGRL_BENCH_CASES, COGRL_BENCH_JOBS, COGRL_BENCH_REPEAT)
"""

from __future__ import annotations

import json
import os
import random
import tempfile
import uuid
from datetime import timedelta
from pathlib import Path
from typing import Any

from bench import report, services
from bench.runner import Host, Stopwatch, Timing, time_case

CASES = int(os.environ.get("COGRL_BENCH_CASES", "10000"))
JOBS = int(os.environ.get("COGRL_BENCH_JOBS", "1000"))
REPEAT = int(os.environ.get("COGRL_BENCH_REPEAT", "20"))
BUDGET_MS = 300.0


def _attention_doc(rng: random.Random) -> bytes:
    from sim.observation import CHANNELS, GRID

    steps = []
    for t in (0, 26, 53, 79):
        att = [[round(rng.random(), 4) for _ in range(GRID)] for _ in range(GRID)]
        view = {
            c: [[float(rng.random() < 0.08) for _ in range(GRID)] for _ in range(GRID)]
            for c in CHANNELS
        }
        steps.append({"t": t, "attention": att, "view": view})
    return json.dumps(
        {
            "format": "cogrl-attention/1",
            "agent": 0,
            "seed": 2_000_000_000,
            "episode_steps": 80,
            "grid": GRID,
            "channels": list(CHANNELS),
            "steps": steps,
        }
    ).encode()


def _metrics(rng: random.Random, n: int) -> dict[str, dict[str, float]]:
    base = max(0.0, min(100.0, 95 - 3.2 * n + rng.gauss(0, 12)))
    out = {}
    for key, mean in (
        ("success_rate", base),
        ("mean_steps", 80 - 0.5 * base),
        ("mean_reward", -1.5 + base / 80),
        ("collisions", rng.random() * 3),
        ("final_distance", 0.1 + rng.random()),
    ):
        std = abs(mean) * 0.1
        out[key] = {"mean": mean, "std": std, "min": mean - std, "max": mean + std}
    return out


def populate(session: Any, cases: int, jobs: int, seed: int = 0, cycles: int = 2) -> dict[str, Any]:
    """Synthetic rows, bulk-inserted: `cases` cases (one to three competing results each), `jobs`
    jobs on their scenarios (one to three restarts with ten-point curves; mostly succeeded, with
    a policy, a picture and attention maps), `cycles` self-learning cycles. Returns ids to look at."""
    from sqlalchemy import insert

    from app.db import utcnow
    from app.library.features import FEATURE_VERSION, extract
    from app.library.service import bump
    from app.models import (
        Artifact,
        Case,
        CaseResult,
        Cycle,
        CycleCandidate,
        Job,
        PolicyRecord,
        Run,
        Spec,
        new_id,
        next_policy_version,
    )
    from app.scenarios.service import canonical, spec_hash
    from learn import registry
    from sim.spec import ScenarioSpec, TaskKind, short_name

    rng = random.Random(seed)
    now = utcnow()
    algorithms = list(registry.ALGORITHMS)
    specs: list[dict[str, Any]] = []
    case_rows, results, case_of_spec = [], [], {}
    seen: set[str] = set()
    for i in range(cases):
        kind: TaskKind = "formation" if i % 2 == 0 else "containment"
        m = 1 if kind == "formation" else 2
        n = m * rng.randint(2 if kind == "formation" else 2, 15)
        while True:  # one case per scenario: draw again on the rare repeat
            spec = ScenarioSpec(
                kind=kind,
                n_agents=n,
                n_landmarks=m,
                map_size=round(3.0 + 9.0 * rng.random(), 3),
                n_obstacles=rng.randint(0, 4),
            )
            digest = spec_hash(spec)
            if digest not in seen:
                seen.add(digest)
                break
        sid = new_id()
        specs.append(
            {"id": sid, "hash": digest, "kind": kind, "body": canonical(spec), "created_at": now}
        )
        cid = new_id()
        algorithm = rng.choice(algorithms)
        hp = registry.get(algorithm).defaults()
        if "lr" in hp:
            hp["lr"] = round(10 ** rng.uniform(-4, -2.5), 6)
        metrics = _metrics(rng, n)
        score = metrics["success_rate"]["mean"] / 100
        history = []
        for k in range(rng.randint(1, 3)):
            rid = new_id()
            outcome = "first" if k == 0 else rng.choice(["replaced", "kept_incumbent", "retested"])
            history.append(
                {
                    "id": rid,
                    "case_id": cid,
                    "job_id": None,
                    "algorithm": algorithm,
                    "hyperparameters": hp,
                    "score": score - 0.05 * k,
                    "score_std": 0.05,
                    "restarts": 3,
                    "budget_env_steps": 20000,
                    "metrics": metrics,
                    "outcome": outcome,
                    "reason": f"synthetic result {k} for the benchmark",
                    "provenance": {"purpose": "online"},
                    "created_at": now - timedelta(hours=3 - k),
                }
            )
        results += history
        age = timedelta(minutes=rng.randint(0, 60 * 24 * 30))
        case_rows.append(
            {
                "id": cid,
                "spec_id": sid,
                "feature_version": FEATURE_VERSION,
                "features": extract(spec),
                "algorithm": algorithm,
                "hyperparameters": hp,
                "score": score,
                "score_std": 0.05,
                "score_lower": score - 0.1,
                "metrics": metrics,
                "restarts": 3,
                "origin": rng.choice(["online", "online", "self_learning", "seeded"]),
                "status": "active",
                "best_result_id": history[0]["id"],
                "created_at": now - age,
                "updated_at": now - age,
                "improved_at": now - age,
                "revisited_at": None,
            }
        )
        case_of_spec[sid] = (cid, history[0]["id"])
    job_rows, run_rows, artifacts, policies = [], [], [], []
    attention = _attention_doc(rng)
    spec_ids = [s["id"] for s in specs]
    for j in range(jobs):
        sid = spec_ids[j % len(spec_ids)]
        cid, best_result = case_of_spec[sid]
        case = case_rows[j % len(case_rows)]
        status = (
            "succeeded" if j % 10 < 8 else rng.choice(["running", "queued", "failed", "cancelled"])
        )
        jid, restarts, budget = new_id(), rng.randint(1, 3), 20000
        per_restart, best_policy = [], None
        for r in range(restarts):
            rid = new_id()
            done = status == "succeeded"
            curve = [
                {
                    "env_steps": s,
                    "updates": s // 8,
                    "wall_s": s / 500,
                    "episodes": 10,
                    "success_rate": min(100.0, s / budget * (60 + 10 * r) + rng.random() * 5),
                    "mean_steps": 70.0,
                    "mean_reward": -1.2 + s / budget,
                    "collisions": 0.5,
                    "final_distance": 0.3,
                }
                for s in range(budget // 10, budget + 1, budget // 10)
            ]
            scores = {
                "episodes": 30,
                "success_rate": curve[-1]["success_rate"],
                "mean_steps": 60.0,
                "mean_reward": -0.4,
                "collisions": 0.4,
                "final_distance": 0.2,
            }
            run_rows.append(
                {
                    "id": rid,
                    "job_id": jid,
                    "restart": r,
                    "seed": rng.randint(0, 10**9),
                    "status": status,
                    "env_steps": budget if done else budget // 2,
                    "updates": 100,
                    "curve": curve if done else curve[:5],
                    "progress": {"evaluation": curve[4]},
                    "metrics": scores if done else None,
                    "wall_s": 40.0,
                    "attempts": 1,
                }
            )
            pid = None
            if done:
                pid, art = new_id(), new_id()
                for stored, media, filename, content in (
                    ("policy", "application/octet-stream", "p.pt", b"x"),
                    ("attention", "application/json", "a.json", attention),
                ):
                    artifacts.append(
                        {
                            "id": art if stored == "policy" else new_id(),
                            "kind": stored,
                            "media_type": media,
                            "filename": filename,
                            "size": len(content),
                            "sha256": "0" * 64,
                            "content": content,
                            "job_id": jid,
                            "run_id": rid,
                            "created_at": now,
                        }
                    )
                policies.append(
                    {
                        "id": pid,
                        "run_id": rid,
                        "job_id": jid,
                        "spec_id": sid,
                        "algorithm": case["algorithm"],
                        "hyperparameters": case["hyperparameters"],
                        "metrics": scores,
                        "artifact_id": art,
                        "created_at": now,
                    }
                )
                best_policy = best_policy or pid
            per_restart.append(
                {
                    "restart": r,
                    "seed": 0,
                    "env_steps": budget,
                    "wall_s": 40.0,
                    "policy_id": pid,
                    **scores,
                }
            )
        result = None
        if status == "succeeded":
            result = {
                "restarts": per_restart,
                "failed_restarts": [],
                "aggregate": case["metrics"],
                "score": {
                    "mean": case["score"],
                    "std": 0.05,
                    "restarts": restarts,
                    "lower": case["score_lower"],
                },
                "policy_id": best_policy,
                "evaluation": {"episodes": 30, "seeds": "validation"},
                "case": {"id": cid, "outcome": "first", "reason": "synthetic"},
            }
        job_rows.append(
            {
                "id": jid,
                "spec_id": sid,
                "status": status,
                "purpose": "online",
                "algorithm": case["algorithm"],
                "hyperparameters": case["hyperparameters"],
                "selection": {
                    "algorithm": case["algorithm"],
                    "hyperparameters": case["hyperparameters"],
                    "source": "case",
                    "reason": "synthetic selection",
                    "confidence": 0.5,
                    "feature_version": FEATURE_VERSION,
                    "features": case["features"],
                    "neighbours": [
                        {
                            "case_id": case_rows[(j + k) % len(case_rows)]["id"],
                            "distance": 0.01 * k,
                            "algorithm": case["algorithm"],
                            "score": 0.5,
                            "restarts": 3,
                            "success_rate": 50.0,
                        }
                        for k in range(1, 6)
                    ],
                },
                "budget_env_steps": budget,
                "restarts": restarts,
                "seed": j,
                "eval_episodes": 30,
                "result": result,
                "cancel_requested": False,
                "owner": None,
                "created_at": now - timedelta(seconds=jobs - j),
                "started_at": now,
                "finished_at": now if status in ("succeeded", "failed", "cancelled") else None,
            }
        )
        # The case's chosen result came from this job: the case page then has curves, picture and attention.
        if status == "succeeded" and j < len(case_rows):
            for res in results:
                if res["id"] == best_result:
                    res["job_id"] = jid
                    break
    # A bulk insert passes the ORM's events by: names and versions are given here, the versions
    # taken from each name's counter in one block (app.models.next_policy_version).
    body_of = {s["id"]: s["body"] for s in specs}
    by_name: dict[str, list[dict[str, Any]]] = {}
    for p in policies:
        by_name.setdefault(short_name(body_of[p["spec_id"]]), []).append(p)
    for name, named in by_name.items():
        first = next_policy_version(session.connection(), name, len(named))
        for version, p in enumerate(named, start=first):
            p.update(name=name, version=version)
    chunk = 2000
    for model, rows in (
        (Spec, specs),
        (Job, job_rows),
        (Run, run_rows),
        (Artifact, artifacts),
        (PolicyRecord, policies),
        (Case, case_rows),
        (CaseResult, results),
    ):
        for i in range(0, len(rows), chunk):
            session.execute(insert(model), rows[i : i + chunk])
    cycle_ids = []
    for c in range(cycles):
        cyc = new_id()
        session.execute(
            insert(Cycle),
            [
                {
                    "id": cyc,
                    "status": "succeeded",
                    "trigger": "beat",
                    "actor": "beat",
                    "plan": {},
                    "budget_env_steps": 400000,
                    "spent_env_steps": 300000,
                    "sampled": [
                        {
                            "case_id": case_rows[k]["id"],
                            "priority": 1.0,
                            "why": "weak",
                            "algorithm": case_rows[k]["algorithm"],
                            "score": 0.4,
                        }
                        for k in range(4)
                    ],
                    "kept": [],
                    "summary": {"filed": 4},
                    "created_at": now - timedelta(hours=c),
                }
            ],
        )
        session.execute(
            insert(CycleCandidate),
            [
                {
                    "id": new_id(),
                    "cycle_id": cyc,
                    "position": k,
                    "case_id": case_rows[k]["id"],
                    "job_id": None,
                    "source": "tpe",
                    "algorithm": case_rows[k]["algorithm"],
                    "hyperparameters": case_rows[k]["hyperparameters"],
                    "why": "TPE",
                    "created_at": now,
                }
                for k in range(6)
            ],
        )
        cycle_ids.append(cyc)
    bump(session)
    session.commit()
    succeeded = next((r["id"] for r in job_rows if r["status"] == "succeeded"), None)
    return {
        "case": case_rows[0]["id"] if case_rows else None,
        "job": succeeded,
        "cycle": cycle_ids[0] if cycle_ids else None,
    }


def pages(ids: dict[str, Any]) -> list[tuple[str, str]]:
    return [
        ("case library, default", "/cases"),
        (
            "case library, filtered and sorted by success",
            "/cases?kind=formation&n_min=4&n_max=20&sort=success&order=asc",
        ),
        ("case library, page 150", "/cases?page=150"),
        ("case", f"/cases/{ids['case']}"),
        ("jobs", "/jobs"),
        ("jobs, page 30", "/jobs?page=30"),
        ("jobs, live fragment", "/jobs/live"),
        ("job", f"/jobs/{ids['job']}"),
        ("job, live fragment", f"/jobs/{ids['job']}/live"),
        ("new job", "/jobs/new"),
        ("algorithms", "/algorithms"),
        ("self-learning", "/self-learning"),
    ]


def measure(url: str, label: str) -> dict[str, Any]:
    from fastapi.testclient import TestClient
    from sqlalchemy.orm import Session

    from app.db import engine_for, get_session
    from app.main import create_app
    from app.migrate import migrate_database

    migrate_database(url)
    engine = engine_for(url)
    clock = Stopwatch()
    with Session(engine) as s:
        ids = populate(s, CASES, JOBS)
    fill_s = clock.wall_s
    if (
        engine.dialect.name == "postgresql"
    ):  # statistics, as autovacuum would gather after a bulk load
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.exec_driver_sql("ANALYZE")
    app = create_app()

    def session_override() -> Any:
        with Session(engine) as s:
            yield s

    app.dependency_overrides[get_session] = session_override
    rows = []
    with TestClient(app, client=("127.0.0.1", 50000)) as c:
        clock = Stopwatch()
        first = c.get(f"/cases/{ids['case']}")
        cold_ms = clock.wall_s * 1000
        assert first.status_code == 200, first.text[:500]
        last: dict[str, Any] = {}
        for name, path in pages(ids):

            def get(path: str = path) -> None:
                resp = last["resp"] = c.get(path)
                assert resp.status_code == 200, (path, resp.status_code, resp.text[:300])

            # after one warm-up: templates compiled, connections pooled
            rows.append(_row(name, path, time_case(get, repeats=REPEAT, warmup=1), last["resp"]))
        # After every change to the library its count and chart are recomputed once per filter
        # (a pass over every case), and the case page's neighbour matrix may reload.
        from app.library.service import bump

        changed: dict[str, Timing] = {name: Timing() for name, _ in pages(ids)[:2]}
        for _ in range(max(3, REPEAT // 4)):
            with Session(engine) as s:
                bump(s)
                s.commit()
            for name, path in pages(ids)[:2]:
                clock = Stopwatch()
                resp = c.get(path)
                changed[name].add(clock.wall_s)
        for name, path in pages(ids)[:2]:
            rows.append(
                _row(f"{name}, first view after a library change", path, changed[name], resp)
            )
    engine.dispose()
    return {"label": label, "rows": rows, "cold_case_ms": cold_ms, "fill_s": fill_s}


def _row(name: str, path: str, timing: Timing, resp: Any) -> dict[str, Any]:
    return {
        "page": name,
        "path": path,
        "median": timing.median_ms,
        "p95": timing.ms(95),
        "max": timing.max_ms,
        "kb": len(resp.content) / 1024,
    }


def section(results: list[dict[str, Any]], before: Host) -> str:
    lines = [
        "## Dashboard pages (`make bench-web`)",
        "",
        f"Server-side render time of every page at {CASES:,} cases and {JOBS:,} jobs (synthetic rows, `bench/web.py`), "
        f"in process through the app (routing, auth, queries, template; no network), {REPEAT} requests per page after "
        f"one warm-up. Host: {before.describe(Host.now())} (other work included). "
        f"Budget: {BUDGET_MS:.0f} ms.",
        "",
    ]
    head = ("page", *(f"{r['label']} median / p95 / max ms" for r in results), "size KiB")
    rows = []
    for i, row in enumerate(results[0]["rows"]):
        cells = [
            f"{r['rows'][i]['median']:.0f} / {r['rows'][i]['p95']:.0f} / {r['rows'][i]['max']:.0f}"
            for r in results
        ]
        page = f"{row['page']} (`{row['path'].split('?')[0][:22]}`)"
        rows.append((page, *cells, f"{row['kb']:.0f}"))
    lines += report.table(head, rows, "l" + "r" * (len(results) + 1))
    worst = max(row["p95"] for r in results for row in r["rows"])
    lines += [
        "",
        "First request of the case page in a fresh process (it loads the matcher's feature matrix; later "
        "views bring it forward by the rows a library change touched): "
        + ", ".join(f"{r['label']} {r['cold_case_ms']:.0f} ms" for r in results)
        + ".",
        f"Worst p95 over all pages: {worst:.0f} ms ({'within' if worst < BUDGET_MS else 'OVER'} the {BUDGET_MS:.0f} ms budget).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    args = report.parser(__doc__).parse_args(argv)
    # The suite's settings (read once per process, so before the app is imported): the test
    # profile, TestClient's `Host: testserver` allowed, a data folder of the bench's own.
    os.environ.update(
        COGRL_PROFILE="test",
        COGRL_DATA_DIR=tempfile.mkdtemp(prefix="cogrl-bench-web-"),
        COGRL_ALLOWED_HOSTS='["testserver"]',
    )
    before, results = Host.now(), []
    name = f"cogrl_bench_web_{uuid.uuid4().hex[:8]}"
    url = None
    try:
        url = services.create_database(name)
        results.append(measure(url, "PostgreSQL"))
    finally:
        from app.db import engine_for

        if url:
            engine_for(url).dispose()
        services.drop_database(name)
    sqlite = Path(tempfile.mkdtemp(prefix="cogrl-bench-web-")) / "bench.sqlite3"
    results.append(measure(f"sqlite:///{sqlite}", "SQLite"))
    report.publish("web", section(results, before), write_docs=not args.no_write)


if __name__ == "__main__":
    main()
