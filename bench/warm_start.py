"""`make bench-warm-start`: a policy's warm start and the library's pick, measured on success.

A case's best policy is a starting point for its neighbours (policy transfer between cases):
crl_cbam's network does not depend on the team size or the map. On scenarios that are not presets
(formation with 7 and 9 agents, containment with 10 agents on a 4 m map), over 3 seeds, this bench
counts the env steps until validation success first reaches the target for:
- scratch: crl_cbam at its registry defaults from random weights;
- warm_start: the same, fine-tuned from the policy of the nearest preset (formation-5,
  containment-8);
- pick: what cognitive control chooses (`select_configuration`, its warm start included) from a
  PostgreSQL library that holds the presets' cases with those policies, filed through the job
  path; when the pick is the defaults with that policy it is the warm_start run itself;
- tpe: Optuna TPE cold over crl_cbam's whole registry space, trial after trial (each up to
  TPE_TRIAL_ENV_STEPS) until one reaches the target; its cost is every trial's env steps.

How the target is read: a learning-curve point every STEP env steps (10 validation episodes)
that reaches the target is confirmed on CONFIRM validation episodes; the run stops at the first
confirmed point. That is the service's stop rule (learn.common.StopRule) without its plateau, so
that a run is either confirmed or spends its budget; since 2026-12-23 it confirms on the
confirmation seeds (1.1e9 + i), earlier records on the curve's own seeds (1e9 + i). A run that never reaches it within its budget counts as its budget (a lower
bound on its cost, marked "≥"). Test seeds are never used. Every finished run is a JSON under
bench/out/transfer/, so the bench resumes where it stopped. Writes its section of
docs/benchmarks.md. Env steps, not wall time, are the measure, so a busy machine changes only
how long the bench takes.

The storage keeps the names it had when this bench was bench/transfer.py (bench/out/transfer/,
the cogrl_bench_transfer database, docs/results/transfer.json), so the sources and runs measured
then are found again; their records call the warm_start arm "transfer" and are read as warm_start.

    python -m bench.warm_start [--targets ...] [--seeds ...] [--arms warm_start scratch pick tpe]
                               [--tpe-trials 10] [--report] [--no-write]
"""

from __future__ import annotations

import json
import os
import statistics
from pathlib import Path
from typing import Any

from bench import report
from bench.runner import Kept, Stopwatch, observed, say
from bench.services import PG_SERVER, create_database
from sim.observation import VERSION as OBSERVATION_VERSION

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "transfer"
LIBRARY_DB = "cogrl_bench_transfer"
# The app's settings are read once per process, so they are set before anything imports the app.
ENV = {
    "DATABASE_URL": f"{PG_SERVER}/{LIBRARY_DB}",
    "COGRL_TORCH_THREADS": "1",
    "COGRL_PROFILE": "development",
    "COGRL_DATA_DIR": str(OUT / "data"),
}
# Every finished run's record, checked in, so the table can be written again without rerunning
# what an earlier session measured (bench/out/ does not outlive a checkout).
RECORDS = ROOT / "docs" / "results" / "transfer.json"
ARMS = ("scratch", "warm_start", "pick", "tpe")
LABELS = {"warm_start": "warm start"}  # how the table names an arm, where not by its name
LEGACY_ARMS = {"transfer": "warm_start"}  # the arms' names in records from before the rename

TARGET = 0.8  # validation success
STEP = 2000  # env steps between learning-curve points
CONFIRM = 30  # validation episodes that confirm a point at the target
SEEDS = (0, 1, 2)
# Sources: the presets' policies at the defaults, trained once (seed 100, not a bench seed).
SOURCES: dict[str, dict[str, Any]] = {
    "formation-5": {"preset": "formation-5", "overrides": {}, "budget": 40_000},
    "formation-10": {"preset": "formation-10", "overrides": {}, "budget": 60_000},
    "containment-8": {"preset": "containment-8", "overrides": {}, "budget": 120_000},
}
TARGETS: dict[str, dict[str, Any]] = {
    "formation-7": {
        "preset": "formation-5",
        "overrides": {"n_agents": 7},
        "source": "formation-5",
        "budget": 60_000,
    },
    # Each target's source is its nearest preset in the bench library's own metric (formation-7:
    # formation-5 at 0.13, formation-10 at 0.16; formation-9: formation-10 at 0.05), which is
    # also the policy cognitive control picks (checked: `policy_is_source` in each pick's JSON).
    "formation-9": {
        "preset": "formation-5",
        "overrides": {"n_agents": 9},
        "source": "formation-10",
        "budget": 60_000,
    },
    "containment-10-4m": {
        "preset": "containment-10",
        "overrides": {"map_size": 4.0},
        "source": "containment-8",
        "budget": 150_000,
    },
}


TPE_TARGETS = ("formation-7", "formation-9")
TPE_TRIAL_ENV_STEPS = 40_000
TPE_MAX_TRIALS = 10  # Optuna's TPE samples at random for its first 10 (n_startup_trials)


def source_policy(name: str) -> bytes:
    from learn.training import train
    from sim import preset

    path = OUT / "sources" / f"{name}.safetensors"
    if path.exists():
        return path.read_bytes()
    src = SOURCES[name]
    clock = Stopwatch()
    outcome = train(preset(src["preset"], **src["overrides"]), "crl_cbam", None, src["budget"], 100)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(outcome.policy_blob)
    say(f"source {name}: {src['budget']} env steps, {clock.wall_s:.0f} s")
    return outcome.policy_blob


def spec_of(target: str) -> Any:
    from sim import preset

    t = TARGETS[target]
    return preset(t["preset"], **t["overrides"])


def until_target(
    spec: Any,
    hp: dict[str, Any] | None,
    budget: int,
    seed: int,
    warm_start: bytes | None,
    algorithm: str = "crl_cbam",
) -> dict[str, Any]:
    """Train until a curve point is confirmed at the target, or to the budget; `warm_start`: the
    policy file the run starts from (None: random weights)."""
    import learn.common as common
    from learn.common import RECALLED, TARGET_MET, StopRule
    from learn.training import train

    # No plateau: a run that does not reach the target counts its whole budget (a lower bound).
    rule = StopRule(success_rate=100 * TARGET, confirm_episodes=CONFIRM, patience=10**9)
    points: list[dict[str, Any]] = []
    common.CURVE_EVERY = STEP
    clock = Stopwatch()
    try:
        outcome = train(spec, algorithm, hp, budget, seed, warm_start=warm_start, stop=rule)
        # A starting policy that already meets the target is recalled at 0 env steps.
        confirmed = {c["env_steps"]: c["success_rate"] for c in outcome.stop["checks"]}
        points = [
            {
                "env_steps": p["env_steps"],
                "success_rate": p["success_rate"],
                **({"confirmed": confirmed[p["env_steps"]]} if p["env_steps"] in confirmed else {}),
            }
            for p in outcome.curve
        ]
        reached = outcome.stop["reason"] in (TARGET_MET, RECALLED)
        env_steps = outcome.env_steps
        success = confirmed[env_steps] if reached else None
    except FloatingPointError as exc:  # a diverged trial (TPE's) costs what it spent
        reached, env_steps, success = False, budget, None
        points.append({"diverged": str(exc)})
    finally:
        common.CURVE_EVERY = None
    return {
        "budget": budget,
        "reached": reached,
        "env_steps": env_steps,
        "success": success,
        "wall_s": round(clock.wall_s, 1),
        "points": points,
    }


def current(record: dict[str, Any]) -> dict[str, Any]:
    """A record with today's arm names (`transfer` was the warm_start arm's name before)."""
    out = dict(record)
    for key in ("arm", "same_as"):
        if out.get(key) in LEGACY_ARMS:
            out[key] = LEGACY_ARMS[out[key]]
    return out


RUNS = Kept(OUT / "runs")


def kept(key: str) -> dict[str, Any] | None:
    """A finished run, also under the name its arm had before the rename."""
    target, arm, seed = key.rsplit("-", 2)
    old = [f"{target}-{o}-{seed}" for o, a in LEGACY_ARMS.items() if a == arm]
    found = next((r for r in map(RUNS.load, [key, *old]) if r is not None), None)
    return None if found is None else current(found)


def cached(key: str, make: Any) -> dict[str, Any]:
    done = kept(key)
    if done is not None:
        return done
    record = {**make(), "observation": OBSERVATION_VERSION}
    RUNS.save(key, record)
    say(
        f"{key}: {'reached' if record['reached'] else 'missed'} at {record['env_steps']} env "
        f"steps ({record['wall_s']} s)"
    )
    return record


def run(target: str, arm: str, seed: int) -> dict[str, Any]:
    """The scratch or warm_start run of crl_cbam's defaults; its JSON, cached."""
    t = TARGETS[target]
    source = t["source"] if arm == "warm_start" else None
    return cached(
        f"{target}-{arm}-{seed}",
        lambda: {
            "target": target,
            "arm": arm,
            "seed": seed,
            "source": source,
            **until_target(
                spec_of(target), None, t["budget"], seed, source_policy(source) if source else None
            ),
        },
    )


# --- the library's pick: cognitive control on a library of the presets' cases ----------------


def _session() -> Any:
    from app.db import session_factory

    return session_factory()()


def library() -> None:
    """A bench database whose library holds each source preset's case, filed through the job
    path (a seed job whose one run finishes with the source policy and its validation metrics)."""
    import sqlalchemy as sa

    from app.jobs import runs as job_runs
    from app.jobs import service as jobs
    from app.library.control import select_configuration
    from app.models import Job, Run, RunStatus
    from app.scenarios import service as specs
    from learn.training import evaluate, load_policy
    from sim import preset
    from sim.evaluation import validation_seeds

    create_database(LIBRARY_DB, keep=True, migrate=True)
    for name, src in SOURCES.items():
        with _session() as s, s.begin():
            spec = preset(src["preset"], **src["overrides"])
            row = specs.store(s, spec)
            if s.scalar(sa.select(Job.id).where(Job.spec_id == row.id, Job.purpose == "seed")):
                continue
            blob = source_policy(name)
            result, _ = evaluate(load_policy(blob), spec, CONFIRM, validation_seeds(CONFIRM))
            selection = select_configuration(s, spec, "crl_cbam", None, warm_start="never")
            job = jobs.insert_job(
                s,
                spec_row=row,
                selection=selection,
                budget_env_steps=src["budget"],
                restarts=1,
                seed=100,
                eval_episodes=CONFIRM,
                purpose="seed",
            )
            run_row = s.get(Run, job.runs[0].id)
            run_row.status, run_row.worker = RunStatus.RUNNING, "bench"
            s.flush()
            job_runs.finish_run(
                s,
                run_row,
                RunStatus.SUCCEEDED,
                metrics=result.summary(),
                policy_blob=blob,
                env_steps=src["budget"],
                worker="bench",
            )
            say(f"library: {name} filed, {result.success_rate:.0f} % on validation")


PICKS = Kept(OUT / "picks")


def pick(target: str) -> dict[str, Any]:
    """What cognitive control chooses for the target on that library (cached)."""
    done = PICKS.load(target)
    if done is not None:
        return dict(done)
    from app.artifacts.service import artifact_bytes
    from app.library.control import select_configuration
    from app.models import Artifact, PolicyRecord
    from app.scenarios import service as specs
    from learn import registry

    library()
    with _session() as s:
        spec = spec_of(target)
        specs.store(s, spec)
        sel = select_configuration(s, spec)
        s.commit()
        defaults = registry.get(sel.algorithm).defaults()
        ws = sel.warm_start
        blob = None
        if ws is not None:
            policy = s.get(PolicyRecord, ws.policy_id)
            blob = artifact_bytes(s.get(Artifact, policy.artifact_id))
        record = {
            "target": target,
            "algorithm": sel.algorithm,
            "hyperparameters": sel.hyperparameters,
            "differs_from_defaults": sorted(
                k for k, v in sel.hyperparameters.items() if defaults.get(k) != v
            ),
            "source": sel.source,
            "reason": sel.reason,
            "warm_start": ws.model_dump() if ws is not None else None,
            "warm_start_note": sel.warm_start_note,
            "policy_is_source": blob is not None
            and blob == source_policy(TARGETS[target]["source"]),
        }
    PICKS.save(target, record)
    return record


def run_pick(target: str, seed: int) -> dict[str, Any]:
    """The pick trained (its JSON, cached). When it is crl_cbam's defaults from scratch, or
    fine-tuned from the source policy, it is that arm's run with the same seed, not a second one."""
    p = pick(target)
    same = None
    if p["algorithm"] == "crl_cbam" and not p["differs_from_defaults"]:
        if p["warm_start"] is None:
            same = "scratch"
        elif p["policy_is_source"]:
            same = "warm_start"

    def make() -> dict[str, Any]:
        if same is not None:
            return {**run(target, same, seed), "arm": "pick", "same_as": same}
        from app.artifacts.service import artifact_bytes
        from app.models import Artifact, PolicyRecord

        start = None
        if p["warm_start"] is not None:
            with _session() as s:
                policy = s.get(PolicyRecord, p["warm_start"]["policy_id"])
                start = artifact_bytes(s.get(Artifact, policy.artifact_id))
        return {
            "target": target,
            "arm": "pick",
            "seed": seed,
            **until_target(
                spec_of(target),
                p["hyperparameters"],
                TARGETS[target]["budget"],
                seed,
                start,
                p["algorithm"],
            ),
        }

    return cached(f"{target}-pick-{seed}", make)


# --- cold TPE -------------------------------------------------------------------------------


def tpe(target: str, seed: int, max_trials: int = TPE_MAX_TRIALS) -> dict[str, Any]:
    """Cold TPE (Optuna) over crl_cbam's registry space, trial after trial until the target or
    `max_trials` (a later call with more resumes the same study: the trials are replayed)."""
    import optuna

    from app.library.importance import distributions

    key = f"{target}-tpe-{seed}"
    record: dict[str, Any] = RUNS.load(key) or {
        "target": target,
        "arm": "tpe",
        "seed": seed,
        "trials": [],
        "observation": OBSERVATION_VERSION,
    }
    dists = distributions("crl_cbam", {})
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.TPESampler(seed=seed))
    for t in record["trials"]:
        study.add_trial(
            optuna.trial.create_trial(params=t["params"], distributions=dists, value=t["value"])
        )
    spec = spec_of(target)
    while len(record["trials"]) < max_trials and not any(t["reached"] for t in record["trials"]):
        asked = study.ask(dists)
        got = until_target(
            spec, asked.params, TPE_TRIAL_ENV_STEPS, seed * 1000 + len(record["trials"]), None
        )
        best = max([p.get("success_rate", 0.0) for p in got["points"]] or [0.0])
        value = best + (100.0 if got["reached"] else 0.0)
        study.tell(asked, value)
        record["trials"].append({"params": asked.params, "value": value, "best": best, **got})
        RUNS.save(key, record)
        say(
            f"{key} trial {len(record['trials'])}: {'reached' if got['reached'] else 'missed'} "
            f"at {got['env_steps']} (best {best:.0f} %)"
        )
    record["reached"] = any(t["reached"] for t in record["trials"])
    record["env_steps"] = sum(t["env_steps"] for t in record["trials"])
    record["wall_s"] = round(sum(t["wall_s"] for t in record["trials"]), 1)
    RUNS.save(key, record)
    return record


def stale(record: dict[str, Any]) -> bool:
    return observed(record) != OBSERVATION_VERSION


def table(records: list[dict[str, Any]], picks: dict[str, dict[str, Any]]) -> str:
    records = [current(r) for r in records]
    lines = [
        f"crl_cbam; env steps until validation success first reaches {TARGET:.0%} (a curve point "
        f"every {STEP} env steps, confirmed on {CONFIRM} validation episodes; test seeds unused); "
        f"seeds {', '.join(map(str, SEEDS))}. Sources: "
        + ", ".join(f"{k} at {v['budget']:,} env steps (seed 100)" for k, v in SOURCES.items())
        + f". tpe: cold TPE over the whole space, trials of up to {TPE_TRIAL_ENV_STEPS:,} env "
        f"steps, at most {TPE_MAX_TRIALS} (fewer where a search was stopped early, `--tpe-trials`), "
        "cost = every trial's env steps. ≥: not reached within the budget or the trials run, "
        "counted as the env steps spent (a lower bound). A cell marked with an observation "
        f"version was measured with an earlier observation than today's ({OBSERVATION_VERSION}) "
        "and is kept until it is rerun; compare it with the others as an older measurement.",
        "",
    ]
    head = (
        "scenario",
        *(f"{LABELS.get(a, a)} (per seed)" for a in ARMS),
        "scratch / warm start",
        "tpe / pick",
    )
    rows = []
    for target in TARGETS:
        cells, means, exact, versions = [], {}, {}, {}
        for arm in ARMS:
            rs = sorted(
                (r for r in records if r["target"] == target and r["arm"] == arm),
                key=lambda r: r["seed"],
            )
            if not rs:
                cells.append("—")
                continue
            means[arm] = statistics.mean(r["env_steps"] for r in rs)
            exact[arm] = all(r["reached"] for r in rs)
            versions[arm] = {observed(r) for r in rs}
            cells.append(
                ", ".join(f"{'' if r['reached'] else '≥'}{r['env_steps']:,}" for r in rs)
                + f" (mean {means[arm]:,.0f})"
                + "".join(sorted({f" (observation {observed(r)})" for r in rs if stale(r)}))
            )
        if not means:
            continue

        def ratio(
            a: str,
            b: str,
            means: dict[str, float] = means,
            exact: dict[str, bool] = exact,
            versions: dict[str, set[int]] = versions,
        ) -> str:
            # Only against a cost that was reached (a bound over a bound says nothing), and only
            # between runs of one observation version (another observation is another learner).
            if a not in means or b not in means or not exact[b]:
                return "—"
            if len(versions[a] | versions[b]) > 1:
                return "—"
            if not means[b]:
                return "recalled"  # the starting policy met the target before any training
            return f"{'' if exact[a] else '≥'}{means[a] / means[b]:.1f}x"

        rows.append((target, *cells, ratio("scratch", "warm_start"), ratio("tpe", "pick")))
    lines += [*report.table(head, rows), "", "The library's pick per scenario:", ""]
    for target, p in picks.items():
        start = f"starts from {p['warm_start']['why']}" if p["warm_start"] else p["warm_start_note"]
        differs = ", ".join(p["differs_from_defaults"]) or "none: the registry defaults"
        lines.append(
            f"- {target}: {p['algorithm']} ({p['source']}); hyperparameters that differ from "
            f"the defaults: {differs}; {start}."
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--targets", nargs="*", default=list(TARGETS), choices=list(TARGETS))
    ap.add_argument("--seeds", nargs="*", type=int, default=list(SEEDS))
    ap.add_argument(
        "--arms", nargs="*", default=["warm_start", "scratch", "pick", "tpe"], choices=ARMS
    )
    ap.add_argument("--report", action="store_true", help="only write the table from the JSONs")
    ap.add_argument(
        "--tpe-trials",
        type=int,
        default=TPE_MAX_TRIALS,
        help="stop each TPE search after this many trials (a lower bound on its cost; resumable)",
    )
    args = ap.parse_args(argv)
    os.environ.update(ENV)
    import torch

    torch.set_num_threads(1)
    if not args.report:
        for target in args.targets:
            for seed in args.seeds:
                for arm in args.arms:
                    if arm in ("warm_start", "scratch"):
                        run(target, arm, seed)
                    elif arm == "pick":
                        run_pick(target, seed)
                    elif arm == "tpe" and target in TPE_TARGETS:
                        tpe(target, seed, args.tpe_trials)
    saved = json.loads(RECORDS.read_text()) if RECORDS.exists() else {"runs": [], "picks": {}}
    found = [*saved["runs"], *(json.loads(p.read_text()) for p in sorted(RUNS.out.glob("*.json")))]
    # a TPE search still under way has no outcome yet
    runs = {
        f"{r['target']}-{r['arm']}-{r['seed']}": r for r in map(current, found) if "reached" in r
    }
    picks = dict(saved["picks"])
    for p in sorted(PICKS.out.glob("*.json")):
        picks[p.stem] = json.loads(p.read_text())
    records = [runs[k] for k in sorted(runs)]
    if not args.no_write:
        RECORDS.write_text(json.dumps({"runs": records, "picks": picks}, indent=1))
    heading = "Policy warm start (`make bench-warm-start`)"
    report.publish("warm-start", table(records, picks), heading, write_docs=not args.no_write)


if __name__ == "__main__":
    main()
