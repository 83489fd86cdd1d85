"""`make bench-self-learning`: does self-learning find something, now that policies succeed?

A library of the presets' cases is seeded with real training runs by `cogrl library seed`, on a
real Celery worker and beat (Redis broker, PostgreSQL bench database); then self-learning cycles run
through the same worker (their candidates are jobs; the worker closes each cycle), until the
stated budget is spent. The bench reads the library before and after: which cases changed their
choice (a challenger whose lower bound cleared the incumbent's mean, the library's own rule),
and each case's success rate on validation episodes (the jobs' own evaluation; test seeds are
never used).

Every finished step is kept under bench/out/self_learning/ (git-ignored), and the bench database
is kept until the report is written, so an interrupted run resumes: run the same command again.
`--fresh` starts over. Writes its section of docs/benchmarks.md. Env steps, not wall time, are the
measure: a busy machine changes how long the bench takes, not its figures.

    python -m bench.self_learning [--cycles 1] [--fresh] [--report] [--no-write]
"""

from __future__ import annotations

import os
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

from bench import report, services
from bench.runner import Host, Kept, Stopwatch, say
from bench.services import PG_SERVER

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "self_learning"
LIBRARY_DB = "cogrl_bench_self_learning"
# A Redis database of its own, so that a test suite on the same server never sees these tasks.
BROKER = os.environ.get("COGRL_BENCH_BROKER", "redis://127.0.0.1:6379/9")
ENV = {
    "DATABASE_URL": f"{PG_SERVER}/{LIBRARY_DB}",
    "BROKER_URL": BROKER,
    "COGRL_TORCH_THREADS": "1",  # two single-thread children beat one two-thread one (bench-loop)
    "COGRL_PROFILE": "development",
    "COGRL_DATA_DIR": str(OUT / "data"),
}

# Six presets, both tasks, both map sizes: each has a neighbour within the match radius, so each
# can be offered a transfer (formation-5 <-> formation-10 <-> ... at 0.25 to 0.35).
PRESETS = (
    "formation-5",
    "formation-10",
    "formation-5-6m",
    "containment-8",
    "containment-10",
    "containment-8-6m",
)
# A first job's budget, not a converged one: what a user's first submission would spend.
ENV_STEPS = 30_000
SEED_RESTARTS = 4  # the incumbents rest on 4 restarts, so a cycle need not re-test them first
CYCLE_RESTARTS = 2  # the rule's minimum for a challenger (scoring.MIN_RESTARTS)
CANDIDATES_PER_CASE = 1
EVAL_EPISODES = 30
WORKER_CONCURRENCY = 2


KEPT = Kept(OUT)
load, save = KEPT.load, KEPT.save


def session() -> Any:
    from app.db import session_factory

    return session_factory()()


def start_service() -> list[subprocess.Popen[bytes]]:
    """The worker and beat, as `cogrl up` runs them. Beat's reaper is what resumes an interrupted
    bench: it requeues runs whose worker stopped reporting and sends queued runs the broker lost.
    It starts no cycle of its own (COGRL_SELF_LEARNING_INTERVAL_S=0): the bench starts them."""
    OUT.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **ENV, "COGRL_SELF_LEARNING_INTERVAL_S": "0"}
    return [
        services.start("worker", "-c", str(WORKER_CONCURRENCY), env=env, log=OUT / "worker.log"),
        services.start("beat", env=env, log=OUT / "beat.log"),
    ]


def wait_jobs(purpose: str) -> None:
    from sqlalchemy import func, select

    from app.models import TERMINAL, Job

    while True:
        with session() as s:
            left = s.scalar(
                select(func.count())
                .select_from(Job)
                .where(Job.purpose == purpose, Job.status.not_in(TERMINAL))
            )
        if not left:
            return
        say(f"  waiting for {left} {purpose} job(s) on the worker")
        time.sleep(30)


def seed_library() -> None:
    from sqlalchemy import func, select

    from app.models import Job

    with session() as s:
        seeded = s.scalar(select(func.count()).select_from(Job).where(Job.purpose == "seed"))
    if seeded:  # resumed: beat's reaper sends again what the interruption cut off
        wait_jobs("seed")
        return
    argv = ["library", "seed", "--algorithm", "crl_cbam"]
    for name in PRESETS:
        argv += ["--preset", name]
    argv += [
        "--env-steps",
        str(ENV_STEPS),
        "--restarts",
        str(SEED_RESTARTS),
        "--eval-episodes",
        str(EVAL_EPISODES),
    ]
    say("seeding: cogrl " + " ".join(argv))
    services.cogrl(*argv, env={**os.environ, **ENV}, quiet=False)


def name_of(body: dict[str, Any]) -> str:
    size = "" if float(body["map_size"]) == 3.0 else f"-{float(body['map_size']):g}m"
    return f"{body['kind']}-{body['n_agents']}{size}"


def library_state() -> list[dict[str, Any]]:
    from sqlalchemy import select

    from app.models import Case, CaseResult
    from learn import registry

    out = []
    with session() as s:
        for c in s.scalars(select(Case).where(Case.status == "active").order_by(Case.id)):
            best = s.get(CaseResult, c.best_result_id) if c.best_result_id else None
            defaults = registry.get(c.algorithm).defaults()
            changed = {k: v for k, v in c.hyperparameters.items() if defaults.get(k) != v}
            warm = (best.provenance or {}).get("warm_start") if best else None
            out.append(
                {
                    "case": c.id,
                    "scenario": name_of(c.spec.body),
                    "algorithm": c.algorithm,
                    "differs_from_defaults": changed,
                    "warm_start": warm,
                    "best_result": c.best_result_id,
                    "score": c.score,
                    "lower": c.score_lower,
                    "restarts": c.restarts,
                    "success": (c.metrics.get("success_rate") or {}).get("mean"),
                    "steps": (c.metrics.get("mean_steps") or {}).get("mean"),
                }
            )
    return out


def run_cycle(index: int) -> dict[str, Any]:
    from sqlalchemy import select

    from app.jobs import service as jobs
    from app.library.schemas import BudgetIn
    from app.models import Cycle, CycleStatus
    from app.self_learning import service as self_learning
    from app.self_learning.schemas import CycleIn

    plan = CycleIn(
        budget=BudgetIn(env_steps=len(PRESETS) * CANDIDATES_PER_CASE * CYCLE_RESTARTS * ENV_STEPS),
        restarts=CYCLE_RESTARTS,
        cases=len(PRESETS),
        candidates_per_case=CANDIDATES_PER_CASE,
        eval_episodes=EVAL_EPISODES,
    )
    with session() as s:
        running = s.scalar(select(Cycle).where(Cycle.status == CycleStatus.RUNNING))
        if running is None:
            before = library_state()
            save(f"cycle{index}_before", before)
            cycle, run_ids = self_learning.start_cycle(
                s, plan=self_learning.make_plan(plan), trigger="api", actor="bench"
            )
            s.commit()
            jobs.send_runs(s, run_ids)
            cycle_id = cycle.id
            say(f"cycle {index}: {len(cycle.candidates)} candidate(s), {len(run_ids)} run(s)")
            for c in cycle.candidates:
                say(f"  {c.source}: {c.why}")
        else:  # resumed: beat's reaper sends again what the interruption cut off
            before, cycle_id = load(f"cycle{index}_before"), running.id
    while True:
        with session() as s:
            cycle = s.get(Cycle, cycle_id)
            assert cycle is not None
            if cycle.status != CycleStatus.RUNNING:
                view = self_learning.cycle_view(s, cycle).model_dump(mode="json")
                for cand in view["tried"]:
                    cand["success"] = job_success(s, cand["job_id"])
                break
        say(f"  cycle {index} running")
        time.sleep(30)
    return {"id": cycle_id, "before": before, "after": library_state(), "cycle": view}


def job_success(s: Any, job_id: str | None) -> dict[str, float] | None:
    """A candidate job's success rate over its restarts (its own validation evaluation)."""
    from app.models import Job

    job = s.get(Job, job_id) if job_id else None
    agg = ((job.result or {}).get("aggregate") or {}) if job else {}
    return agg.get("success_rate")


def spent(purpose: str) -> int:
    from sqlalchemy import func, select

    from app.models import Job, Run

    with session() as s:
        return int(
            s.scalar(
                select(func.coalesce(func.sum(Run.env_steps), 0))
                .join(Job)
                .where(Job.purpose == purpose)
            )
            or 0
        )


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{x:.0f} %"


def _choice(row: dict[str, Any]) -> str:
    start = "fine-tuned" if row.get("warm_start") else "scratch"
    differs = ", ".join(f"{k}={v}" for k, v in sorted(row["differs_from_defaults"].items()))
    return f"{row['algorithm']} {'defaults' if not differs else differs}, {start}"


def _candidate(c: dict[str, Any]) -> str:
    sr = c.get("success") or {}
    got = (
        f"{sr['mean']:.0f} % ({sr.get('min', sr['mean']):.0f} to {sr.get('max', sr['mean']):.0f})"
        if sr
        else "–"
    )
    return f"{c['source']}: {got}, {c.get('outcome') or c.get('job_status')}"


def render(result: dict[str, Any]) -> str:
    """The section, from the bench's saved result alone."""
    cfg = result["config"]
    seeded = result["seeded"]
    cycles = result["cycles"]
    per_cycle = len(cfg["presets"]) * cfg["candidates_per_case"] * cfg["cycle_restarts"]
    # Results from before these fields were kept (observation 1, 2026-12-16) name neither.
    where = f"Observation version {cfg['observation']}, on {cfg['host']}. " if "host" in cfg else ""
    lines = [
        where
        + f"A library of {len(cfg['presets'])} preset cases ({', '.join(cfg['presets'])}), seeded "
        f"by `cogrl library seed` on a real Celery worker ({cfg['worker_concurrency']} processes, "
        f"one torch thread each, {cfg['cores']} cores): crl_cbam at its registry defaults, "
        f"{cfg['seed_restarts']} restarts of {cfg['env_steps']:,} env steps per case "
        f"({seeded['env_steps']:,} env steps in all). Then {len(cycles)} self-learning "
        f"cycle(s) through the same worker, each with {cfg['candidates_per_case']} candidate per "
        f"case and {cfg['cycle_restarts']} restarts of {cfg['env_steps']:,} env steps per "
        f"candidate (budget {per_cycle * cfg['env_steps']:,} env steps per cycle; spent "
        f"{result['cycle_env_steps']:,}). Success: % of {cfg['eval_episodes']} validation episodes "
        "(the jobs' own evaluation, mean over restarts; test seeds unused). A choice changes only "
        "when a challenger with at least 2 restarts clears the incumbent's mean with its lower "
        "bound (the library's rule, app/library/scoring.py).",
        "",
    ]
    first = {r["case"]: r for r in (cycles[0]["before"] if cycles else seeded["library"])}
    last = {r["case"]: r for r in (cycles[-1]["after"] if cycles else seeded["library"])}
    head = (
        "case",
        "seeded choice",
        "success seeded",
        *(f"cycle {i + 1} candidate (success, outcome)" for i in range(len(cycles))),
        "choice after",
        "success after",
        "gain",
    )
    rows = []
    changed = 0
    gains = []
    for case_id, before in sorted(first.items(), key=lambda kv: kv[1]["scenario"]):
        after = last.get(case_id, before)
        moved = after["best_result"] != before["best_result"]
        changed += moved
        gain = (after["success"] or 0) - (before["success"] or 0)
        gains.append(gain)
        cells = []
        for cyc in cycles:
            mine = [c for c in cyc["cycle"]["tried"] if c["case_id"] == case_id]
            cells.append("; ".join(_candidate(c) for c in mine) or "–")
        rows.append(
            (
                before["scenario"],
                _choice(before),
                _pct(before["success"]),
                *cells,
                _choice(after) if moved else "unchanged",
                _pct(after["success"]),
                f"{gain:+.0f} points",
            )
        )
    lines += report.table(head, rows)
    n = max(1, len(first))
    mean_before = statistics.mean((r["success"] or 0) for r in first.values()) if first else 0
    mean_after = statistics.mean((r["success"] or 0) for r in last.values()) if last else 0
    lines += [
        "",
        f"Choices changed: **{changed} of {len(first)}** (goal: at least a third, "
        f"{-(-len(first) // 3)}); mean success over the cases {mean_before:.0f} % -> "
        f"{mean_after:.0f} % ({sum(gains) / n:+.1f} points per case). A case's success after "
        "includes the pooled re-evaluation of an incumbent that was re-tested, so an unchanged "
        "case can move too.",
        "",
        "Why each candidate was proposed, and what the rule said:",
        "",
    ]
    for i, cyc in enumerate(cycles, 1):
        for c in cyc["cycle"]["tried"]:
            lines.append(
                f"- cycle {i}, {first.get(c['case_id'], {}).get('scenario', c['case_id'])} "
                f"({c['source']}): {c['why']}. {c.get('reason') or ''}".rstrip()
            )
    end = cycles[-1]["cycle"].get("finished_at") if cycles else None
    load = result.get("load")
    began = "" if load is None else f", load average {load:.2f} when it began"
    lines += [
        "",
        f"Wall time: from {result.get('started') or '?'} (the bench database created) to "
        f"{end or '?'} (the last cycle closed), seeding and cycles on the worker's "
        f"{cfg['worker_concurrency']} processes{began}. Env steps, not wall time, are the "
        "measure: what else shares the cores changes the wall time, not the figures.",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--cycles", type=int, default=1, help="cycles to run after seeding")
    ap.add_argument("--fresh", action="store_true", help="start over")
    ap.add_argument("--report", action="store_true", help="only write the report from the JSONs")
    args = ap.parse_args(argv)
    os.environ.update(ENV)  # before the app's settings are first read
    from sim.observation import VERSION as OBSERVATION_VERSION

    if args.fresh:
        services.drop_database(LIBRARY_DB)
        for f in OUT.glob("*.json"):
            f.unlink()
    clock = Stopwatch()
    db = load("library_db")
    if db is None:
        services.create_database(LIBRARY_DB)
        services.cogrl("migrate", env={**os.environ, **ENV}, quiet=False)
        # What the run is measured on is kept from its start: `--report` may run elsewhere, later.
        host = Host.now()
        db = {
            "name": LIBRARY_DB,
            "created": host.date("%Y-%m-%dT%H:%M:%SZ"),
            "load": host.load[0],
            "host": host.machine,
            "observation": OBSERVATION_VERSION,
        }
        save("library_db", db)
    cycles = load("cycles") or []
    if not args.report:
        procs = start_service()
        try:
            seed_library()
            if load("seeded") is None:
                save("seeded", {"library": library_state(), "env_steps": spent("seed")})
            while len(cycles) < args.cycles:
                cycles.append(run_cycle(len(cycles) + 1))
                save("cycles", cycles)
        finally:
            services.stop(procs, 60)
    with session() as s:  # cycles recorded before the success column existed
        for cand in (c for cyc in cycles for c in cyc["cycle"]["tried"] if "success" not in c):
            cand["success"] = job_success(s, cand["job_id"])
    result = {
        "seeded": load("seeded"),
        "cycles": cycles,
        "cycle_env_steps": spent("self_learning"),
        "wall_s": clock.wall_s,
        "started": db.get("created"),
        "load": db.get("load"),
        "config": {
            "presets": PRESETS,
            "env_steps": ENV_STEPS,
            "seed_restarts": SEED_RESTARTS,
            "cycle_restarts": CYCLE_RESTARTS,
            "candidates_per_case": CANDIDATES_PER_CASE,
            "eval_episodes": EVAL_EPISODES,
            "worker_concurrency": WORKER_CONCURRENCY,
            "cores": Host.now().cores,
            # A database created before these were kept (this run's, 2026-12-23) lacks them.
            "host": db.get("host") or Host.now().machine,
            "observation": db.get("observation", OBSERVATION_VERSION),
        },
    }
    save("result", result)
    heading = "Self-learning on success (`make bench-self-learning`)"
    report.publish("self-learning", render(result), heading, write_docs=not args.no_write)


if __name__ == "__main__":
    main()
