"""`make bench-learn`: the paper's learning experiments, run for real, written to docs/results.md.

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
at its defaults, within the paper's 30 minutes per seed on this 2-core machine).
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

The report (tables, curves and the speed section) is built from the runs' JSON files alone: it
writes docs/results.md, docs/learning-curves.png, docs/results/learn-b<budget>.json (every run's
summary, so the figures survive bench/out) and the bench-learn section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import platform
import re
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench import report
from bench.runner import Host, Stopwatch, observed, say
from learn import registry
from sim.observation import VERSION as OBSERVATION_VERSION

if TYPE_CHECKING:
    from sim.evaluation import Policy
    from sim.spec import ScenarioSpec

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "learn"
DOCS = report.DOCS
ALGORITHMS = tuple(registry.ALGORITHMS)
TITLES = {name: algorithm.title for name, algorithm in registry.ALGORITHMS.items()}
OURS = "crl_cbam"  # the paper's method; the others are its baselines
# The yardsticks every table shows beside the learners, by their kind in the reference files.
YARDSTICKS = {
    "scripted": "scripted reference (full information)",
    "random": "random policy",
    "stay": "stand-still policy",
}
# The paper's Table 2 (crl-cbam-paper.txt, section 5.2): steps, success %, rewards at N = 8, then
# N = 14. Figures about the paper, so keyed by the paper's names for its methods.
PAPER = {
    "crl_cbam": (13.8, 100, -0.49, 13.1, 100, -0.62),
    "maddpg": (80.21, 0, -1.58, 80, 0, -4.62),
    "r_maddpg": (31.07, 70, -0.94, 80, 0, -2.9),
    "transfer": (17.7, 95, -0.67, 14.58, 87, -0.84),
}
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
        # one seed by default; `--curve-seeds 3` for the goals' three
        for seed in range(args.curve_seeds):
            for preset in ("formation-5", "containment-8"):
                add(OURS, preset, seed)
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
                    add(OURS, preset, seed, variant, v["hp"])
    if "ablation" in exps:
        for seed in range(args.curve_seeds):
            add(OURS, "formation-15", seed)
            for variant, hp in ABLATIONS.items():
                add(OURS, "formation-15", seed, variant, hp)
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
    machine = Host.now().describe()  # at the start, as the run's wall time reads it
    clock = Stopwatch()
    outcome = train(spec, run["algorithm"], run["hp"], run["budget"], run["seed"])
    wall = clock.wall_s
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
    say(
        f"{run['key']}: {outcome.env_steps} env steps, {outcome.updates} updates, {wall:.0f} s; "
        + ", ".join(
            f"{k}: {v['success_rate']:.0f}% {v['mean_reward']:.3f}" for k, v in evals.items() if v
        )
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


def load(
    out: Path, budget: int | None
) -> tuple[list[dict[str, Any]], dict[str, Any], dict[str, Any]]:
    """The runs of one budget, or with `budget=None` those of the per-preset budgets (BUDGETS);
    a robustness variant's runs at that budget times its factor, as bench.learn plans them."""
    every = [
        r
        for r in (json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json")))
        if r.get("budget") == planned_budget(r["preset"], r["variant"], budget)
    ]
    # Only today's observation: a policy of another one saw other inputs (bench.learn reruns it).
    runs = [r for r in every if observed(r) == OBSERVATION_VERSION]
    if len(runs) < len(every):
        print(
            f"left out {len(every) - len(runs)} run(s) of an earlier observation than "
            f"{OBSERVATION_VERSION} under {out}; `python -m bench.learn` reruns them"
        )
    scripted: dict[str, Any] = {"random": {}, "stay": {}}
    for p in sorted(out.glob("scripted_e*.json")):
        scripted.update(json.loads(p.read_text()))
    for kind in ("random", "stay"):
        for p in sorted(out.glob(f"{kind}_e*.json")):
            scripted[kind].update(json.loads(p.read_text()))
    meta_path = out / f"meta_b{budget or 'presets'}.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return runs, scripted, meta


def pick(
    runs: list[dict[str, Any]], algorithm: str, preset: str, variant: str = ""
) -> list[dict[str, Any]]:
    return [
        r
        for r in runs
        if r["algorithm"] == algorithm and r["preset"] == preset and r["variant"] == variant
    ]


def spread(values: Sequence[float], digits: int = 2) -> str:
    """mean ± standard deviation over seeds (± 0 with one seed), and the seed count."""
    if not values:
        return "–"
    mean = statistics.fmean(values)
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{mean:.{digits}f} ± {sd:.{digits}f}"


def metric(rs: list[dict[str, Any]], preset: str, key: str, digits: int = 2) -> str:
    vals = [r["eval"][preset][key] for r in rs if r["eval"].get(preset)]
    return spread(vals, digits)


def yardsticks(scripted: dict[str, Any], preset: str) -> list[tuple[str, dict[str, Any] | None]]:
    """Each yardstick's label and its summary on the preset (None where not evaluated): the
    scripted reference's sit at the top of `scripted`, the others' under their kind."""
    return [
        (label, (scripted if kind == "scripted" else scripted[kind]).get(preset))
        for kind, label in YARDSTICKS.items()
    ]


def table2(runs: list[dict[str, Any]], scripted: dict[str, Any]) -> list[str]:
    head = (
        "method",
        "seeds",
        "N=8 steps",
        "N=8 success %",
        "N=8 reward",
        "N=14 steps",
        "N=14 success %",
        "N=14 reward",
    )
    rows: list[list[object]] = []
    for a in ALGORITHMS:
        r8, r14 = (pick(runs, a, p) for p in TABLE2)
        if not r8 and not r14:
            continue
        cells = [f"{len(r8)}/{len(r14)}"]
        for rs, p in zip((r8, r14), TABLE2):
            cells += [
                metric(rs, p, "mean_steps", 1),
                metric(rs, p, "success_rate", 0),
                metric(rs, p, "mean_reward"),
            ]
        rows.append([f"{TITLES[a]} (ours)", *cells])
    for i, label in enumerate(YARDSTICKS.values()):
        cells = []
        for p in TABLE2:
            s = yardsticks(scripted, p)[i][1]
            cells += (
                [f"{s['mean_steps']:.1f}", f"{s['success_rate']:.0f}", f"{s['mean_reward']:.2f}"]
                if s
                else ["–"] * 3
            )
        rows.append([label, "–", *cells])
    rows += ([f"{TITLES[a]} (paper)", "–", *row] for a, row in PAPER.items())
    return report.table(head, rows)


def convergence(curve: list[dict[str, Any]], tol: float = 0.05) -> int | None:
    """Updates at the first curve point after which the validation reward stays within `tol` of
    its final level (the mean of the last two points)."""
    if len(curve) < 3:
        return None
    final = statistics.fmean(p["mean_reward"] for p in curve[-2:])
    if final - curve[0]["mean_reward"] <= tol:
        return None  # no improvement to converge to
    for i, p in enumerate(curve):
        if all(abs(q["mean_reward"] - final) <= tol for q in curve[i:]):
            return int(p["updates"])
    return None


def updates_to_success(curve: list[dict[str, Any]], level: float = 80.0) -> int | None:
    """Updates at the first curve point from which validation success stays at `level` % or above.

    Episodes end on success, so a policy that succeeds sooner has fewer of the calm last steps and
    its mean per-step reward can fall while success rises (formation-15 at observation 2): the
    reward rule above then reads "not converged" for a run that has learned the task."""
    for i, p in enumerate(curve):
        if all(q["success_rate"] >= level for q in curve[i:]):
            return int(p["updates"])
    return None


def of_runs(values: list[int], runs: int, none: str) -> str:
    """Mean and spread of the runs that reached a point, saying how many did when not all did:
    a mean over 1 of 3 runs must not read as a mean over 3."""
    if not values:
        return none
    cell = spread(values, 0)
    return cell if len(values) == runs else f"{cell} ({len(values)} of {runs} runs)"


def curves_table(runs: list[dict[str, Any]], scripted: dict[str, Any]) -> list[str]:
    head = (
        "preset",
        "method",
        "seeds",
        "success %",
        "reward",
        "steps",
        "collisions / episode",
        "updates in the run",
        "updates to converge",
        "updates to 80 % success",
    )
    rows: list[list[object]] = []
    for p in CURVES:
        for a in ALGORITHMS:
            rs = pick(runs, a, p)
            if not rs:
                continue
            conv = [c for c in (convergence(r["curve"]) for r in rs) if c is not None]
            reach = [c for c in (updates_to_success(r["curve"]) for r in rs) if c is not None]
            rows.append(
                [
                    p,
                    TITLES[a],
                    len(rs),
                    metric(rs, p, "success_rate", 0),
                    metric(rs, p, "mean_reward"),
                    metric(rs, p, "mean_steps", 1),
                    metric(rs, p, "collisions", 1),
                    spread([r["updates"] for r in rs], 0),
                    of_runs(conv, len(rs), "not converged"),
                    of_runs(reach, len(rs), "not reached"),
                ]
            )
        for label, s in yardsticks(scripted, p):
            if s:
                rows.append(
                    [
                        p,
                        label,
                        "–",
                        f"{s['success_rate']:.0f}",
                        f"{s['mean_reward']:.2f}",
                        f"{s['mean_steps']:.1f}",
                        f"{s['collisions']:.1f}",
                        *["–"] * 3,
                    ]
                )
    return report.table(head, rows)


def robustness_table(runs: list[dict[str, Any]], scripted: dict[str, Any]) -> list[str]:
    head = ("trained on", "evaluated on", "method", "seeds", "success %", "reward", "steps")
    rows: list[list[object]] = []
    for src, targets in ROBUST.items():
        for t in targets:
            for a in ALGORITHMS:
                rs = [r for r in pick(runs, a, src) if t in r["eval"]]
                if not rs:
                    continue
                if all(r["eval"][t] is None for r in rs):
                    # The two empty cells ride in this one, as `| |`: table() writes `|  |`.
                    na = f"n/a: critics and heads sized for n = {rs[0]['n_agents']} | |"
                    rows.append([src, t, TITLES[a], len(rs), na])
                    continue
                rows.append(
                    [
                        src,
                        t,
                        TITLES[a],
                        len(rs),
                        metric(rs, t, "success_rate", 0),
                        metric(rs, t, "mean_reward"),
                        metric(rs, t, "mean_steps", 1),
                    ]
                )
            for variant, v in ROBUST_VARIANTS.get(src, {}).items():
                rs = [r for r in pick(runs, OURS, src, variant) if t in r["eval"]]
                if rs:
                    said = ", ".join(f"{k} {x}" for k, x in v["hp"].items())
                    there = f"{src} ({said}; there: {metric(rs, src, 'success_rate', 0)} %)"
                    rows.append(
                        [
                            there,
                            t,
                            TITLES[OURS],
                            len(rs),
                            metric(rs, t, "success_rate", 0),
                            metric(rs, t, "mean_reward"),
                            metric(rs, t, "mean_steps", 1),
                        ]
                    )
            for label, s in yardsticks(scripted, t):
                if s:
                    rows.append(
                        [
                            "–",
                            t,
                            label,
                            "–",
                            f"{s['success_rate']:.0f}",
                            f"{s['mean_reward']:.2f}",
                            f"{s['mean_steps']:.1f}",
                        ]
                    )
    return report.table(head, rows)


def ablation_table(runs: list[dict[str, Any]]) -> list[str]:
    head = (
        "crl_cbam at formation-15",
        "seeds",
        "success %",
        "reward",
        "steps",
        "collisions / episode",
        "final distance (m)",
    )
    rows: list[list[object]] = []
    p = "formation-15"
    for variant, label in (
        ("", "full (CBAM + communication, own credit)"),
        ("no_cbam", "without CBAM"),
        ("no_comm", "without communication"),
        ("team_credit", "team credit (the team mean for every agent)"),
    ):
        rs = pick(runs, OURS, p, variant)
        if rs:
            rows.append(
                [
                    label,
                    len(rs),
                    metric(rs, p, "success_rate", 0),
                    metric(rs, p, "mean_reward"),
                    metric(rs, p, "mean_steps", 1),
                    metric(rs, p, "collisions", 1),
                    metric(rs, p, "final_distance"),
                ]
            )
    return report.table(head, rows)


def speed_table(runs: list[dict[str, Any]]) -> list[str]:
    head = (
        "algorithm",
        "N",
        "preset",
        "runs",
        "env steps per run",
        "agent-steps/s (whole loop)",
        "updates/s",
    )
    rows: list[list[object]] = []
    for a in ALGORITHMS:
        for p in ("containment-8", "containment-14", "formation-15"):
            rs = pick(runs, a, p)
            if rs:
                rows.append(
                    [
                        TITLES[a],
                        rs[0]["n_agents"],
                        p,
                        len(rs),
                        rs[0]["env_steps"],
                        spread([r["agent_steps_per_s"] for r in rs], 0),
                        spread([r["updates"] / r["train_wall_s"] for r in rs], 1),
                    ]
                )
    return report.table(head, rows)


def kept_sections(doc: Path) -> str:
    """Other benches' sections of `doc` (bench.report's markers, such as bench-torchrl's), with
    their headings, to carry over when this bench writes the file anew."""
    if not doc.exists():
        return ""
    found = re.findall(
        r"(?:\n## [^\n]*\n\n)?<!-- bench-[\w-]+:start -->.*?<!-- bench-[\w-]+:end -->",
        doc.read_text(),
        flags=re.S,
    )
    return "".join(f"\n{section.strip(chr(10))}\n" for section in found)


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex="col")
    for row, p in enumerate(CURVES):
        for col, key in enumerate(("success_rate", "mean_reward")):
            ax = axes[row][col]
            for a in ALGORITHMS:
                for i, r in enumerate(pick(runs, a, p)):
                    xs = [q["env_steps"] for q in r["curve"]]
                    ax.plot(
                        xs,
                        [q[key] for q in r["curve"]],
                        color=f"C{ALGORITHMS.index(a)}",
                        alpha=0.8,
                        label=TITLES[a] if i == 0 else None,
                        marker=".",
                    )
            ax.set_title(
                f"{p}: {'success %' if col == 0 else 'per-step reward'} (validation seeds)"
            )
            if col == 0:
                ax.set_ylim(-5, 105)
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("environment steps")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def goals_table(runs: list[dict[str, Any]], scripted: dict[str, Any]) -> list[str]:
    """The learning goals against what was measured, each figure from the runs."""
    rows: list[list[object]] = []

    def mean(rs: list[dict[str, Any]], preset: str, key: str) -> float | None:
        vals = [r["eval"][preset][key] for r in rs if r["eval"].get(preset)]
        return statistics.fmean(vals) if vals else None

    for p, goal in (
        ("formation-5", 95),
        ("containment-8", 95),
        ("formation-15", 90),
        ("containment-14", 90),
    ):
        rs = pick(runs, OURS, p)
        m = mean(rs, p, "success_rate")
        if m is not None:
            rows.append(
                [
                    f"at least {goal} % success on {p}",
                    f"{m:.0f} % ({len(rs)} seed{'s' if len(rs) > 1 else ''})",
                    "met" if m >= goal else f"{goal - m:.0f} points",
                ]
            )
        steps, ref = mean(rs, p, "mean_steps"), scripted.get(p)
        if steps is not None and ref:
            verdict = (
                "met" if steps <= ref["mean_steps"] else f"{steps - ref['mean_steps']:.1f} steps"
            )
            rows.append(
                [
                    f"mean steps on {p} at or below the scripted controller's {ref['mean_steps']:.1f}",
                    f"{steps:.1f}",
                    verdict,
                ]
            )
    for src, targets in ROBUST.items():
        for t in targets:
            m = mean(pick(runs, OURS, src), t, "success_rate")
            if m is not None:
                claim = "at least 80 %" if not t.endswith("6m") else "reported beside it"
                short = (
                    (f"{max(0.0, 80 - m):.0f} points" if m < 80 else "met")
                    if not t.endswith("6m")
                    else "–"
                )
                rows.append([f"{claim} on {t}, zero-shot from {src}", f"{m:.0f} %", short])
    for p in TABLE2:
        ours = mean(pick(runs, OURS, p), p, "success_rate")
        baselines = {a: mean(pick(runs, a, p), p, "success_rate") for a in ALGORITHMS if a != OURS}
        others = {a: v for a, v in baselines.items() if v is not None}
        if ours is not None and others:
            best = max(others, key=lambda a: others[a])
            verdict = (
                "leads"
                if ours > others[best]
                else f"{TITLES[best]} leads by {others[best] - ours:.0f} points"
            )
            rows.append(
                [
                    f"CRL-CBAM leads every baseline on {p} (success)",
                    f"{ours:.0f} % against {TITLES[best]}'s {others[best]:.0f} %",
                    verdict,
                ]
            )
    return report.table(("goal", "measured (crl_cbam, mean over seeds)", "short by"), rows)


def describe(
    runs: list[dict[str, Any]], meta: dict[str, Any], budget: int | None, episodes: int
) -> str:
    wall = sum(r["wall_s"] for r in runs)
    seeds = sorted({r["seed"] for r in runs})
    if budget:
        what = f"**{budget:,} environment steps per run** (every algorithm, every preset, registry defaults)"
    else:
        per = {r["preset"]: r["budget"] for r in runs}
        what = (
            "**per-preset budgets of environment steps** ("
            + ", ".join(f"{p} {b:,}" for p, b in sorted(per.items()))
            + "; every algorithm at its registry defaults)"
        )
    return (
        f"Observation version {OBSERVATION_VERSION} (docs/observation.md). Budget: {what}; "
        f"{len(runs)} training runs, seeds {seeds}; evaluation: {episodes} episodes on test seeds "
        f"2,000,000,000 + i, greedy actions; learning curves on 10 validation episodes (1e9 + i). "
        f"Sum of the runs' wall times {wall / 60:.1f} min"
        + (
            f", the last invocation of the bench {meta['wall_s'] / 60:.1f} min with "
            f"{meta['jobs']} run{'' if meta['jobs'] == 1 else 's'} in parallel on {meta['machine']}, "
            f"finished {meta['finished_at']}"
            if meta
            else ""
        )
        + ". Mean ± standard deviation over seeds."
    )


def supplement(
    out: Path, budget: int, episodes: int, scripted: dict[str, Any]
) -> tuple[list[str], list[dict[str, Any]]]:
    runs, _, meta = load(out, budget)
    if not runs:
        return [], []
    return [
        f"## Table 2 again at {budget:,} environment steps per run",
        "",
        describe(runs, meta, budget, episodes),
        "",
        *table2(runs, scripted),
        "",
        *goals_table(runs, scripted),
        "",
    ], runs


def write_report(
    out: Path,
    budget: int | None,
    episodes: int,
    write_docs: bool = True,
    also: list[int] | None = None,
) -> str:
    runs, scripted, meta = load(out, budget)
    if not runs:
        raise SystemExit(f"no runs with budget {budget} under {out}")
    what = describe(runs, meta, budget, episodes)
    extra: list[str] = []
    extra_runs: dict[int, list[dict[str, Any]]] = {}
    for b in also or []:
        lines, extra_runs[b] = supplement(out, b, episodes, scripted)
        extra += lines
    speed = speed_table(runs)
    parts = [
        "# Results of `make bench-learn`",
        "",
        "Written by `python -m bench.learn` from the runs' JSON (copied to "
        f"`docs/results/learn-b{budget or 'presets'}.json`); do not edit the tables by hand.",
        "",
        what,
        "",
        "## Group containment (our Table 2)",
        "",
        "Steps: mean episode length, failures at the 80-step cap. Success: % of episodes. Reward: mean per-step "
        "reward. The paper's rows are its own world and budget (30 min per seed); ours are this machine's.",
        "",
        *table2(runs, scripted),
        "",
        "### Against the learning goals",
        "",
        *goals_table(runs, scripted),
        "",
        *extra,
        "## Formation control: learning curves and updates to converge",
        "",
        "![learning curves](learning-curves.png)",
        "",
        "Updates to converge: the first curve point after which the validation reward stays within 0.05 of its "
        "final level, and improved on the first point by more than that (paper: 6,200 for CRL-CBAM, 7,500 for the "
        "others at N = 15). An update is one gradient step for the replay learners and one PPO rollout (of "
        "epochs x minibatches steps) for TRANSFER. Updates to 80 % success: the first curve point from which "
        "the validation success (10 episodes) stays at 80 % or above. Episodes end on success, so the per-step "
        "reward can fall while success rises, and the reward rule alone can miss a run that has learned the task.",
        "",
        *curves_table(runs, scripted),
        "",
        "## Robustness: trained on one preset, evaluated unchanged on twice the team, 3 m and 6 m maps",
        "",
        *robustness_table(runs, scripted),
        "",
        "## Ablation: CRL-CBAM with and without CBAM and communication (N = 15)",
        "",
        *ablation_table(runs),
        "",
        "## Training speed",
        "",
        "Agent-steps per second of the whole loop (collection, inference, updates and the learning-curve "
        "evaluations), from each run's own wall time, one torch thread per run, two runs at a time on the "
        "2-core machine. Each record names its host and the load average at its start "
        "(`docs/results/learn-bpresets.json`): runs that shared the cores with other work read below the loop's "
        "own speed, which `make bench-loop` measures on an idle machine (docs/benchmarks.md).",
        "",
        *speed,
        "",
    ]
    text = "\n".join(parts)
    if write_docs:
        notes = DOCS / "results-notes.md"
        if notes.exists():
            text += "\n" + notes.read_text()
        (DOCS / "results.md").write_text(text + kept_sections(DOCS / "results.md"))
        plot(runs, DOCS / "learning-curves.png")
        (DOCS / "results").mkdir(exist_ok=True)
        for run_budget, rs in [(budget, runs), *extra_runs.items()]:
            summary = {"meta": load(out, run_budget)[2], "scripted": scripted, "runs": rs}
            (DOCS / "results" / f"learn-b{run_budget or 'presets'}.json").write_text(
                json.dumps(summary, indent=1)
            )
        report.write(
            "learn", what + "\n\n" + "\n".join(speed), "Training loop (`make bench-learn`)"
        )
    print(text)
    return text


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
    before, clock = Host.now(), Stopwatch()  # what else shares the cores bears on every wall time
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
            "wall_s": round(clock.wall_s, 1),
            "machine": before.describe(),
            "python": platform.python_version(),
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        (args.out / f"meta_b{args.budget or 'presets'}.json").write_text(json.dumps(meta, indent=1))
    references(sorted({p for r in runs for p in r["evals"]}), args.episodes, args.out)
    also = [int(b) for b in args.also_budgets.split(",") if b]
    write_report(args.out, args.budget, args.episodes, write_docs=not args.no_write, also=also)


if __name__ == "__main__":
    main()
