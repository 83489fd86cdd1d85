"""`make bench-learn`: the learning experiments of issue 4, run for real, written to docs/results.md.

Every run trains one algorithm on one preset for one seed with the same budget of environment
steps (registry defaults, nothing tuned on test seeds), then evaluates the final policy with the
docs/scenarios.md protocol on test seeds (2e9 + i, never used for anything else). Each run writes one
JSON under the output folder and is skipped when that JSON exists, so an interrupted run resumes
and the report can be rebuilt from the files alone (`--report-only`). A full run and a quick run
are the same code with other flags.

    python -m bench.learn [--budget N] [--seeds 3] [--episodes 100] [--jobs 2]
                          [--experiments table2,curves,robustness,ablation] [--presets a,b] [--report-only] [--quick]
                          [--algorithms a,b] [--runs KEY,...] [--list]

Without `--budget` every preset trains for its own budget (BUDGETS: what CRL-CBAM needs there
at its defaults, within issue 11's 30 minutes per seed on this 2-core machine).
`--list` prints the planned run keys (and which are done); `--runs KEY,...` or `--algorithms a,b`
trains only those, so a table's missing seeds are one command, e.g.
`python -m bench.learn --experiments table2 --runs maddpg_containment-8_s1_b120000 --no-write`.
`--quick`: CRL-CBAM alone on formation-5 and containment-8, one seed (`--curve-seeds K`: K), with the robustness
evaluations of both (under 30 minutes).

Experiments:
- table2: containment-8 and containment-14, every algorithm, `--seeds` seeds (the paper's Table 2);
- curves: formation-5 and formation-15, every algorithm, `--curve-seeds` seeds (learning curves,
  updates to converge);
- robustness: the formation-5 and containment-8 policies of the runs above, evaluated unchanged on
  formation-10 / containment-10 on the 3 m and 6 m maps (algorithms whose critics fit one n skip);
- ablation: crl_cbam without CBAM and without communication at N = 15 (formation-15), beside the
  full crl_cbam of the curves;
- the scripted reference (sim.evaluation.SlotPolicy) on every evaluated preset;
- training speed: agent-steps per second of the whole loop, from the runs' own wall times.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench import sections
from sim.observation import VERSION as OBSERVATION_VERSION

if TYPE_CHECKING:
    from sim.evaluation import Policy
    from sim.spec import ScenarioSpec

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "learn"
ALGORITHMS = ("crl_cbam", "maddpg", "r_maddpg", "transfer")
TABLE2 = ("containment-8", "containment-14")
CURVES = ("formation-5", "formation-15")
ROBUST = {
    "formation-5": ("formation-10", "formation-10-6m"),
    "containment-8": ("containment-10", "containment-10-6m"),
}
# Robustness also from policies trained beside another team (crl_cbam's `extra_team`, off by
# default). The evaluated team size is never trained on, so those stay zero-shot: formation-5's
# extra team of 8 is smaller than 10; containment's teams are whole multiples of its 2 landmarks,
# and no even size lies between 8 and 10, so containment-8's is 12, which brackets 10 from above
# (docs/decisions.md, "Training beside a larger team"). The budget counts both teams' env steps:
# formation's is twice the preset's, so each team gets the preset's own (at the preset's, 20,000
# each, its zero-shot stayed at 30 %); containment's is the preset's (on validation seeds 120,000
# over both teams gave 100 % on containment-10, 240,000 gave 93 %).
# preset -> variant -> its hyperparameters and its budget in times the preset's.
ROBUST_VARIANTS: dict[str, dict[str, dict[str, Any]]] = {
    "formation-5": {"extra_team_8": {"hp": {"extra_team": 8}, "budget_factor": 2}},
    "containment-8": {"extra_team_12": {"hp": {"extra_team": 12}, "budget_factor": 1}},
}
ABLATIONS: dict[str, dict[str, Any]] = {
    "no_cbam": {"use_cbam": False},
    "no_comm": {"use_comm": False},
    "team_credit": {"credit": "team"},
}
# Env steps per run when --budget is not given: per preset, so the larger teams get more.
BUDGETS = {
    "formation-5": 40000,
    "formation-15": 100000,
    "containment-8": 120000,
    "containment-14": 150000,
}


def planned_budget(preset: str, variant: str, budget: int | None) -> int:
    """A run's env steps: `--budget` or the preset's, times a robustness variant's factor."""
    factor = ROBUST_VARIANTS.get(preset, {}).get(variant, {}).get("budget_factor", 1)
    return int((budget or BUDGETS[preset]) * factor)


def plan(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every training run the chosen experiments need, each once (robustness reuses policies)."""
    runs: dict[str, dict[str, Any]] = {}

    def add(
        algorithm: str, preset: str, seed: int, variant: str = "", hp: dict[str, Any] | None = None
    ) -> None:
        budget = planned_budget(preset, variant, args.budget)
        key = f"{algorithm}{'-' + variant if variant else ''}_{preset}_s{seed}_b{budget}"
        evals = [preset]
        robust = not variant or variant in ROBUST_VARIANTS.get(preset, {})
        if "robustness" in args.experiments and preset in ROBUST and robust:
            evals += list(ROBUST[preset])
        if key in runs:
            runs[key]["evals"] = list(dict.fromkeys(runs[key]["evals"] + evals))
            return
        runs[key] = {
            "key": key,
            "algorithm": algorithm,
            "variant": variant,
            "preset": preset,
            "seed": seed,
            "hp": dict(hp or {}),
            "budget": budget,
            "evals": evals,
        }

    exps = args.experiments
    if "quick" in exps:
        for seed in range(
            args.curve_seeds
        ):  # one by default; `--curve-seeds 3` for the goals' three
            for preset in ("formation-5", "containment-8"):
                add("crl_cbam", preset, seed)
        for run in runs.values():
            run["evals"] += list(ROBUST[run["preset"]])
        return list(runs.values())
    for algorithm in ALGORITHMS:
        if "table2" in exps or "robustness" in exps:
            for preset in TABLE2 if "table2" in exps else ("containment-8",):
                for seed in range(
                    args.seeds if preset in TABLE2 and "table2" in exps else args.curve_seeds
                ):
                    add(algorithm, preset, seed)
        if "curves" in exps or "robustness" in exps:
            for preset in CURVES if "curves" in exps else ("formation-5",):
                for seed in range(args.curve_seeds):
                    add(algorithm, preset, seed)
    if "robustness" in exps:
        for preset, variants in ROBUST_VARIANTS.items():
            for variant, v in variants.items():
                for seed in range(args.curve_seeds):
                    add("crl_cbam", preset, seed, variant, v["hp"])
    if "ablation" in exps:
        for seed in range(args.curve_seeds):
            add("crl_cbam", "formation-15", seed)
            for variant, hp in ABLATIONS.items():
                add("crl_cbam", "formation-15", seed, variant, hp)
    # Filters, so that any one run (or a table's missing seeds) is one command:
    # `--list` prints the keys, `--runs KEY,...` trains exactly those.
    only = [p for p in args.presets.split(",") if p]
    algorithms = [a for a in args.algorithms.split(",") if a]
    keys = [k for k in args.runs.split(",") if k]
    unknown = sorted(set(algorithms) - set(ALGORITHMS)) + sorted(set(keys) - set(runs))
    if unknown:
        raise SystemExit(f"not in the plan of these experiments: {', '.join(unknown)}")
    return [
        r
        for r in runs.values()
        if (not only or r["preset"] in only)
        and (not algorithms or r["algorithm"] in algorithms)
        and (not keys or r["key"] in keys)
    ]


def observed(record: dict[str, Any]) -> int:
    """The observation version a run's policy saw; records from before the field are 1's."""
    return int(record.get("observation", 1))


def host(load: float | None = None) -> str:
    """The CPU a run trained on: training is deterministic per host (its float kernels), and what
    shared the cores bears on every wall time, so each record says both (`load`: read now if None)."""
    load = os.getloadavg()[0] if load is None else load
    return f"{sections.host()}, load average {load:.2f} at the start"


def evaluate_on(
    policy: Policy, spec: ScenarioSpec, algorithm: str, names: list[str], episodes: int
) -> dict[str, Any]:
    """The policy's summary on each named preset's test seeds; None where it cannot act there."""
    from learn import registry
    from learn.training import evaluate
    from sim import preset
    from sim.evaluation import test_seeds

    evals: dict[str, Any] = {}
    for name in names:
        target = preset(name)
        if (
            target.n_agents != spec.n_agents
            and not registry.get(algorithm).capabilities.team_size_free
        ):
            evals[name] = None  # its critics and per-agent heads are sized for the training team
            continue
        result, _ = evaluate(policy, target, episodes, test_seeds(episodes))
        evals[name] = result.summary()
    return evals


def execute(run: dict[str, Any], episodes: int, out: Path) -> dict[str, Any]:
    """Train, evaluate on test seeds, write the run's JSON (and its policy) and return it."""
    import torch

    torch.set_num_threads(1)
    from learn import registry
    from learn.training import load_policy, train
    from sim import preset

    path = out / "runs" / f"{run['key']}.json"
    blob_path = out / "policies" / f"{run['key']}.safetensors"
    spec = preset(run["preset"])
    if path.exists():
        done = json.loads(path.read_text())
        # A run of an earlier observation measured another agent: rerun it, never mix the two.
        if observed(done) == OBSERVATION_VERSION:
            # A run trained for Table 2 alone lacks the robustness maps: evaluate its kept policy
            # on them instead of training it again.
            missing = [n for n in run["evals"] if n not in done["eval"]]
            if missing and blob_path.exists():
                policy = load_policy(blob_path.read_bytes())
                done["eval"].update(evaluate_on(policy, spec, run["algorithm"], missing, episodes))
                path.write_text(json.dumps(done, indent=1))
            return done
    machine = host()
    t0 = time.perf_counter()
    outcome = train(spec, run["algorithm"], run["hp"], run["budget"], run["seed"])
    wall = time.perf_counter() - t0
    blob_path.parent.mkdir(parents=True, exist_ok=True)
    blob_path.write_bytes(outcome.policy_blob)
    evals = evaluate_on(
        load_policy(outcome.policy_blob), spec, run["algorithm"], run["evals"], episodes
    )
    record = {
        **run,
        "env_steps": outcome.env_steps,
        "updates": outcome.updates,
        "train_wall_s": round(outcome.wall_s, 2),
        "wall_s": round(wall, 2),
        "agent_steps_per_s": round(outcome.env_steps * spec.n_agents / outcome.wall_s, 1),
        "n_agents": spec.n_agents,
        "curve": outcome.curve,
        "eval": evals,
        "episodes": episodes,
        "hyperparameters": registry.parse(run["algorithm"], run["hp"]).model_dump(),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "host": machine,
        "observation": OBSERVATION_VERSION,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1))
    print(
        f"{time.strftime('%H:%M:%S')} {run['key']}: {outcome.env_steps} env steps, {outcome.updates} updates, "
        f"{wall:.0f} s; "
        + ", ".join(
            f"{k}: {v['success_rate']:.0f}% {v['mean_reward']:.3f}" for k, v in evals.items() if v
        ),
        flush=True,
    )
    return record


def _execute(job: tuple[dict[str, Any], int, str]) -> dict[str, Any]:
    return execute(job[0], job[1], Path(job[2]))  # run the bench under `nice` to yield to others


class StayPolicy:
    """Every agent stays put: collision-free from a collision-free start, and no closer to a slot.
    A learner that learned only to avoid the collision penalty scores exactly this."""

    def reset(self, batch_size: int) -> None:
        pass

    def act(self, obs: Any, state: Any) -> Any:
        import numpy as np

        return np.zeros(obs.vec.shape[:2], dtype=np.int64)


def references(presets: list[str], episodes: int, out: Path) -> None:
    """The scripted reference (full information, no learning), the random policy and the
    stand-still policy on every preset, on the test seeds: the yardsticks of every table."""
    from sim import preset
    from sim.evaluation import RandomPolicy, SlotPolicy, evaluate, test_seeds

    for kind, make in (
        ("scripted", SlotPolicy),
        ("random", lambda spec: RandomPolicy(spec.n_agents)),
        ("stay", lambda spec: StayPolicy()),
    ):
        path = out / f"{kind}_e{episodes}.json"
        done = json.loads(path.read_text()) if path.exists() else {}
        for name in presets:
            if name not in done:
                spec = preset(name)
                done[name] = evaluate(make(spec), spec, episodes, test_seeds(episodes))[0].summary()
        path.write_text(json.dumps(done, indent=1))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--budget",
        type=int,
        default=None,
        help="environment steps per training run (default: BUDGETS)",
    )
    ap.add_argument("--seeds", type=int, default=3, help="training seeds per algorithm for Table 2")
    ap.add_argument(
        "--curve-seeds", type=int, default=1, help="seeds for curves, robustness and ablation"
    )
    ap.add_argument("--episodes", type=int, default=100, help="evaluation episodes on test seeds")
    ap.add_argument(
        "--jobs", type=int, default=2, help="training runs in parallel (one torch thread each)"
    )
    ap.add_argument("--experiments", default="table2,curves,robustness,ablation")
    ap.add_argument(
        "--quick", action="store_true", help="crl_cbam on formation-5 and containment-8, one seed"
    )
    ap.add_argument(
        "--presets",
        default="",
        help="comma-separated: train only the planned runs on these presets "
        "(e.g. containment-8 for Table 2's first half)",
    )
    ap.add_argument(
        "--algorithms", default="", help="comma-separated: train only these algorithms' runs"
    )
    ap.add_argument(
        "--runs", default="", help="comma-separated run keys (see --list): train only these"
    )
    ap.add_argument("--list", action="store_true", help="print the planned run keys and stop")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--report-only", action="store_true", help="rebuild the report from the JSONs there"
    )
    ap.add_argument("--no-write", action="store_true", help="do not touch docs/")
    ap.add_argument(
        "--also-budgets",
        default="",
        help="comma-separated budgets of earlier runs there whose Table 2 "
        "is added to the report (e.g. a longer table2-only run)",
    )
    args = ap.parse_args(argv)
    args.experiments = {"quick"} if args.quick else set(args.experiments.split(","))
    args.out.mkdir(parents=True, exist_ok=True)
    runs = plan(args)
    if args.list:
        status = {
            p.stem: "(done)"
            if observed(json.loads(p.read_text())) == OBSERVATION_VERSION
            else "(earlier observation: reruns)"
            for p in (args.out / "runs").glob("*.json")
        }
        for r in runs:
            print(r["key"], status.get(r["key"], ""))
        return
    load = os.getloadavg()[0]  # what else shares the cores bears on every wall time
    t0 = time.time()
    if not args.report_only:
        jobs = [(r, args.episodes, str(args.out)) for r in runs]
        # Seed 0 of every algorithm and preset first, ablation variants last: a run cut short still
        # leaves a table with every row.
        order = [*CURVES, *TABLE2]
        jobs.sort(key=lambda j: (j[0]["variant"] != "", j[0]["seed"], order.index(j[0]["preset"])))
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(args.jobs) as pool:
            for _ in pool.imap_unordered(_execute, jobs):
                pass
        meta = {
            "budget": args.budget or BUDGETS,
            "seeds": args.seeds,
            "curve_seeds": args.curve_seeds,
            "episodes": args.episodes,
            "jobs": args.jobs,
            "experiments": sorted(args.experiments),
            "wall_s": round(time.time() - t0, 1),
            "machine": host(load),
            "python": platform.python_version(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        (args.out / f"meta_b{args.budget or 'presets'}.json").write_text(json.dumps(meta, indent=1))
    references(sorted({p for r in runs for p in r["evals"]}), args.episodes, args.out)
    from bench.learn_report import write_report

    also = [int(b) for b in args.also_budgets.split(",") if b]
    write_report(args.out, args.budget, args.episodes, write_docs=not args.no_write, also=also)


if __name__ == "__main__":
    main()
