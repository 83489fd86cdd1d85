"""`make bench-cognition`: warm start against cold start, self-learning, and selection latency.

Everything runs through the service's own code on a PostgreSQL bench database: seed jobs and
self-learning cycles are real jobs whose runs execute here through `worker.runner.run_training`
(the worker's code path); the warm start is `select_configuration` on that library. Results of
every finished step are kept under bench/out/cognition/ (git-ignored), so an interrupted run
resumes where it stopped: run the same command again. `--fresh` starts over.

Writes its section of docs/benchmarks.md, between the bench-cognition markers.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

ROOT = Path(__file__).resolve().parent.parent
# --smoke: the same steps in a few minutes, to check the machinery (nothing is written to docs/).
SMOKE = "--smoke" in sys.argv
OUT = ROOT / "bench" / "out" / ("cognition-smoke" if SMOKE else "cognition")
PG_SERVER = os.environ.get("COGRL_BENCH_PG", "postgresql+psycopg://postgres@127.0.0.1:5432")
LIBRARY_DB = "cogrl_bench_cognition" + ("_smoke" if SMOKE else "")
os.environ.update(
    DATABASE_URL=f"{PG_SERVER}/{LIBRARY_DB}",
    COGRL_TORCH_THREADS="1",
    COGRL_PROFILE="development",
    COGRL_DATA_DIR=str(OUT / "data"),
)

# Sized for about an hour on two shared cores: small formations, a small network, short trials.
# The architecture is fixed for every configuration (warm and cold alike); everything else in
# crl_cbam's registry space is searched.
FIXED = {
    "channels": 8,
    "hidden": 32,
    "heads": 2,
    "head_dim": 8,
    "conv_layers": 1,
    "relation_layers": 1,
}
TRIAL_ENV_STEPS = 10_000
LIBRARY_ENV_STEPS = 6000  # per restart of the seed jobs and of the cycles' candidates
# Target: mean per-step reward >= -0.45 at a learning-curve point (10 validation episodes, every
# tenth of a trial): the agents hold, on average over the episode, within about 0.45 m of their
# slots. Standing still scores -0.56 to -0.65 on these maps (printed per scenario), so only a
# policy that learned reaches it. A success-rate target (40 % within 0.3 m, 6000 env steps) was
# tried first: no method reached it on the first scenario, so it would have measured nothing.
TARGET_REWARD = -0.45
# Success when every agent is within 0.3 m of its slot (SCENARIOS.md's default is 0.1 m), so that
# success rates are not all zero at these budgets; they are reported alongside.
THRESHOLD = 0.3
MAX_TRIALS = 6
SEEDS: tuple[int, ...] = (0, 1)
CYCLES = 2
# (n_agents, map side, obstacles, layout seed): the library is built on SOURCES; TARGETS are not in it.
SOURCES = {"formation n=3 L=2.0": (3, 2.0, 0, 0), "formation n=4 L=2.5": (4, 2.5, 0, 0)}
TARGETS = {
    "formation n=3 L=2.2": (3, 2.2, 0, 1),
    "formation n=4 L=2.2": (4, 2.2, 0, 3),
    "formation n=3 L=2.4": (3, 2.4, 0, 2),
}
LATENCY_SIZES: tuple[int, ...] = (1_000, 10_000, 100_000)
LATENCY_REQUESTS = 400
if SMOKE:
    TRIAL_ENV_STEPS, LIBRARY_ENV_STEPS, MAX_TRIALS, CYCLES, SEEDS = 600, 600, 2, 1, (0,)
    LATENCY_SIZES, LATENCY_REQUESTS = (1_000,), 50
    TARGETS = dict(list(TARGETS.items())[:1])


def scenario(n: int, side: float, obstacles: int, seed: int) -> dict[str, Any]:
    return {
        "task": {
            "kind": "formation",
            "n_agents": n,
            "n_landmarks": 1,
            "success_threshold": THRESHOLD,
        },
        "environment": {"map_size": side, "n_obstacles": obstacles, "seed": seed},
    }


def load(name: str) -> Any:
    path = OUT / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def save(name: str, value: Any) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{name}.json").write_text(json.dumps(value, indent=1, default=str))


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# --- the library: seed jobs, then self-learning cycles, all through the service -------------


def session() -> Session:
    from app.db import session_factory

    return session_factory()()


def run_pending() -> None:
    """Run every queued run of the bench database here, as a worker would."""
    from sqlalchemy import select, update

    from app.models import Run
    from worker.runner import run_training

    with session() as s, s.begin():  # a run cut off by an earlier interruption starts again
        s.execute(update(Run).where(Run.status == "running").values(status="queued"))
    while True:
        with session() as s:
            run_id = s.scalar(
                select(Run.id).where(Run.status == "queued").order_by(Run.id).limit(1)
            )
        if run_id is None:
            return
        say(f"  run {run_id}: {run_training(run_id)}")


def library_stats() -> dict[str, Any]:
    from sqlalchemy import select

    from app.models import Case

    with session() as s:
        cases = s.scalars(select(Case).where(Case.status == "active")).all()
        rows: list[dict[str, Any]] = [
            {
                "case": c.id,
                "score": c.score,
                "lower": c.score_lower,
                "restarts": c.restarts,
                "success": (c.metrics.get("success_rate") or {}).get("mean"),
                "reward": (c.metrics.get("mean_reward") or {}).get("mean"),
            }
            for c in cases
        ]
    n = max(1, len(rows))
    return {
        "cases": len(rows),
        "mean_score": sum(r["score"] for r in rows) / n,
        "mean_success": sum(r["success"] or 0 for r in rows) / n,
        "mean_reward": sum(r["reward"] or 0 for r in rows) / n,
        "per_case": rows,
    }


def build_library() -> dict[str, Any]:
    from sqlalchemy import func, select

    from app import jobs
    from app.cognition import self_learning
    from app.models import Cycle, Job, Run
    from app.schemas import BudgetIn, CycleIn, JobIn

    started = time.perf_counter()
    with session() as s:
        if not s.scalar(select(func.count()).select_from(Job).where(Job.purpose == "seed")):
            for name, params in SOURCES.items():
                body = JobIn(
                    **scenario(*params),
                    algorithm="crl_cbam",
                    hyperparameters=FIXED,
                    budget=BudgetIn(env_steps=LIBRARY_ENV_STEPS),
                    restarts=2,
                    eval_episodes=10,
                )
                jobs.create_job(s, body, purpose="seed")
                say(f"seed job for {name}")
            s.commit()
    run_pending()
    seed_steps = _env_steps("seed")
    cycles = load("cycles") or []
    plan = CycleIn(
        budget=BudgetIn(env_steps=2 * 2 * LIBRARY_ENV_STEPS * len(SOURCES)),
        restarts=2,
        cases=len(SOURCES),
        candidates_per_case=2,
        fixed_hyperparameters=FIXED,
        eval_episodes=10,
    )
    while len(cycles) < CYCLES:
        with session() as s:
            running = s.scalar(select(Cycle).where(Cycle.status == "running"))
            before = load("cycle_before") if running else library_stats()
            if running is None:
                cycle, _ = self_learning.start_cycle(
                    s, plan=self_learning.make_plan(plan), trigger="api", actor="bench"
                )
                s.commit()
                save("cycle_before", before)
                say(f"cycle {len(cycles) + 1}: {len(cycle.candidates)} candidate(s)")
        run_pending()
        with session() as s:
            closed = self_learning.advance(s)
            s.commit()
            ended = (
                s.get(Cycle, closed[0])
                if closed
                else s.scalar(select(Cycle).order_by(Cycle.created_at.desc()))
            )
            assert (
                ended is not None
            )  # a cycle exists: the one found running or the one started above
            spent = (
                s.scalar(
                    select(func.coalesce(func.sum(Run.env_steps), 0))
                    .join(Job)
                    .where(Job.id.in_([c.job_id for c in ended.candidates]))
                )
                or 0
            )
            cycles.append(
                {
                    "id": ended.id,
                    "before": before,
                    "after": library_stats(),
                    "spent_env_steps": int(spent),
                    "candidates": len(ended.candidates),
                    "outcomes": ended.summary.get("outcomes"),
                    "kept": ended.kept,
                }
            )
        save("cycles", cycles)
    library = {
        "seed_env_steps": seed_steps,
        "cycles": cycles,
        "wall_s": time.perf_counter() - started,
    }
    save("library", library)
    return library


def _env_steps(purpose: str) -> int:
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


# --- warm start against cold start ------------------------------------------------------------


class Reached(Exception):
    def __init__(self, env_steps: int, point: dict[str, Any]) -> None:
        self.env_steps, self.point = env_steps, point


def trial(spec: Any, hp: dict[str, Any], seed: int) -> dict[str, Any]:
    """Train until a curve point reaches the target (compute = env steps so far) or the trial's budget."""
    from learn.training import train

    best = {"success_rate": 0.0, "mean_reward": -2.0}

    def progress(p: Any) -> None:
        if p.evaluation is not None:
            best.update(
                success_rate=max(best["success_rate"], p.evaluation["success_rate"]),
                mean_reward=max(best["mean_reward"], p.evaluation["mean_reward"]),
            )
            if p.evaluation["mean_reward"] >= TARGET_REWARD:
                raise Reached(p.env_steps, p.evaluation)

    start = time.perf_counter()
    try:
        train(spec, "crl_cbam", hp, TRIAL_ENV_STEPS, seed, progress)
        return {
            "reached": False,
            "env_steps": TRIAL_ENV_STEPS,
            "best": best,
            "wall_s": time.perf_counter() - start,
        }
    except Reached as hit:
        return {
            "reached": True,
            "env_steps": hit.env_steps,
            "best": best,
            "wall_s": time.perf_counter() - start,
        }


def standing_still(spec: Any) -> float:
    """Mean per-step reward of agents that never move, on the same validation episodes."""
    import numpy as np

    from sim.evaluation import evaluate, validation_seeds

    class Still:
        def reset(self, batch_size: int) -> None:
            pass

        def act(self, obs: Any, state: Any) -> Any:
            return np.zeros(obs.vec.shape[:2], dtype=np.int64)

    return evaluate(Still(), spec, 10, validation_seeds(10))[0].mean_reward


def search(mode: str, name: str, seed: int) -> dict[str, Any]:
    """TPE over the same space and trial budget: cold, or warm with cognitive control's portfolio first."""
    import optuna
    from optuna.trial import create_trial

    from app import specs
    from app.cognition.control import select_configuration
    from app.cognition.proposals import distributions
    from app.schemas import RecommendationIn

    key = f"search-{mode}-{name.replace(' ', '_').replace('=', '')}-{seed}"
    record = load(key) or {
        "mode": mode,
        "scenario": name,
        "seed": seed,
        "trials": [],
        "selection": None,
    }
    body = RecommendationIn(**scenario(*TARGETS[name]))
    spec = specs.build(body)
    dists = distributions("crl_cbam", FIXED)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.TPESampler(seed=seed))
    if mode == "warm":
        if record["selection"] is None:
            with session() as s:
                sel = select_configuration(s, spec)
            record["selection"] = {
                "source": sel.source,
                "reason": sel.reason,
                "confidence": sel.confidence,
                "neighbours": [(n.case_id, n.distance) for n in sel.neighbours],
                "portfolio": [p.hyperparameters for p in sel.portfolio],
            }
        queued: list[dict[str, Any]] = []
        for hp in record["selection"]["portfolio"]:  # distinct in the searched space, in order
            params = {k: hp[k] for k in dists}
            if params not in queued:
                queued.append(params)
        for params in queued[len(record["trials"]) :]:
            study.enqueue_trial(params)
    elif mode == "defaults":
        from learn import registry

        study.enqueue_trial(
            {k: v for k, v in registry.get("crl_cbam").defaults().items() if k in dists}
        )
    for t in record["trials"]:
        study.add_trial(create_trial(params=t["params"], distributions=dists, value=t["value"]))
    limit = 1 if mode == "defaults" else MAX_TRIALS
    while len(record["trials"]) < limit and not any(t["reached"] for t in record["trials"]):
        asked = study.ask(dists)
        result = trial(spec, {**FIXED, **asked.params}, seed * 1000 + len(record["trials"]))
        value = result["best"]["mean_reward"] + result["best"]["success_rate"] / 1000
        study.tell(asked, value)
        record["trials"].append({"params": asked.params, "value": value, **result})
        save(key, record)
        say(
            f"  {mode} {name} seed {seed} trial {len(record['trials'])}: reached={result['reached']} "
            f"env_steps={result['env_steps']} best={result['best']}"
        )
    record["still_reward"] = standing_still(spec)
    record["env_steps"] = sum(t["env_steps"] for t in record["trials"])
    record["reached"] = any(t["reached"] for t in record["trials"])
    save(key, record)
    return record


def warm_cold() -> list[dict[str, Any]]:
    rows = []
    for name in TARGETS:
        for seed in SEEDS:
            row = {
                m: search(m, name, seed)
                for m in ("warm", "cold", "defaults" if seed == SEEDS[0] else "")
                if m
            }
            rows.append({"scenario": name, "seed": seed, **row})
    return rows


def main() -> None:
    import torch

    torch.set_num_threads(1)  # as a worker process does (worker/celery_app.py); two shared cores
    from bench.cognition_latency import create_database, drop_database, latency
    from bench.cognition_report import render, write_report

    if "--fresh" in sys.argv:
        drop_database(PG_SERVER, LIBRARY_DB)
        for f in OUT.glob("*.json"):
            f.unlink()
    started = time.perf_counter()
    if load("library_db") is None:
        create_database(PG_SERVER, LIBRARY_DB)
        from app.db import migrate_database

        migrate_database(os.environ["DATABASE_URL"])
        save("library_db", {"name": LIBRARY_DB})
    say("building the library: seed jobs, then self-learning cycles")
    library = load("library") or build_library()
    say("warm start against cold start on scenarios not in the library")
    rows = warm_cold()
    say("selection latency")
    lat = load("latency") or latency(PG_SERVER, LATENCY_SIZES, LATENCY_REQUESTS, say)
    save("latency", lat)
    drop_database(PG_SERVER, LIBRARY_DB)  # all the report needs is under bench/out/cognition now
    parts: dict[str, Any] = dict(
        library=library,
        rows=rows,
        latency=lat,
        wall_s=time.perf_counter() - started,
        config={
            "trial_env_steps": TRIAL_ENV_STEPS,
            "library_env_steps": LIBRARY_ENV_STEPS,
            "target_reward": TARGET_REWARD,
            "threshold": THRESHOLD,
            "max_trials": MAX_TRIALS,
            "fixed": FIXED,
            "sources": SOURCES,
            "targets": TARGETS,
            "cycles": CYCLES,
        },
    )
    print(render(**parts)) if SMOKE else write_report(**parts)


if __name__ == "__main__":
    main()
