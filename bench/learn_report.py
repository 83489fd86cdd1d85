"""Tables, curves and the speed section of `make bench-learn`, built only from the runs' JSON files.

Writes docs/results.md, docs/learning-curves.png, docs/results/learn-b<budget>.json (every run's
summary, so the figures survive bench/out) and the `bench-learn` section of docs/benchmarks.md.
"""

from __future__ import annotations

import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.learn import OBSERVATION_VERSION, ROBUST_VARIANTS, observed, planned_budget

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
ALGORITHMS = ("crl_cbam", "maddpg", "r_maddpg", "transfer")
TITLES = {
    "crl_cbam": "CRL-CBAM",
    "maddpg": "MADDPG",
    "r_maddpg": "R-MADDPG",
    "transfer": "TRANSFER",
    "scripted": "scripted reference (full information)",
}
# The paper's Table 2 (crl-cbam-paper.txt, section 5.2): steps, success %, rewards at N = 8, then N = 14.
PAPER = {
    "crl_cbam": (13.8, 100, -0.49, 13.1, 100, -0.62),
    "maddpg": (80.21, 0, -1.58, 80, 0, -4.62),
    "r_maddpg": (31.07, 70, -0.94, 80, 0, -2.9),
    "transfer": (17.7, 95, -0.67, 14.58, 87, -0.84),
}
START, END = "<!-- bench-learn:start -->", "<!-- bench-learn:end -->"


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


def table2(runs: list[dict[str, Any]], scripted: dict[str, Any]) -> list[str]:
    head = [
        "| method | seeds | N=8 steps | N=8 success % | N=8 reward | N=14 steps | N=14 success % | N=14 reward |",
        "|---|---|---|---|---|---|---|---|",
    ]
    lines = []
    for a in ALGORITHMS:
        r8, r14 = pick(runs, a, "containment-8"), pick(runs, a, "containment-14")
        if not r8 and not r14:
            continue
        cells = [f"{len(r8)}/{len(r14)}"]
        for rs, p in ((r8, "containment-8"), (r14, "containment-14")):
            cells += [
                metric(rs, p, "mean_steps", 1),
                metric(rs, p, "success_rate", 0),
                metric(rs, p, "mean_reward"),
            ]
        lines.append(f"| {TITLES[a]} (ours) | " + " | ".join(cells) + " |")
    cells = []
    for p in ("containment-8", "containment-14"):
        s = scripted.get(p)
        cells += (
            [f"{s['mean_steps']:.1f}", f"{s['success_rate']:.0f}", f"{s['mean_reward']:.2f}"]
            if s
            else ["–"] * 3
        )
    lines.append(f"| {TITLES['scripted']} | – | " + " | ".join(cells) + " |")
    for kind, label in (("random", "random policy"), ("stay", "stand-still policy")):
        cells = []
        for p in ("containment-8", "containment-14"):
            s = scripted[kind].get(p)
            cells += (
                [f"{s['mean_steps']:.1f}", f"{s['success_rate']:.0f}", f"{s['mean_reward']:.2f}"]
                if s
                else ["–"] * 3
            )
        lines.append(f"| {label} | – | " + " | ".join(cells) + " |")
    for a, row in PAPER.items():
        lines.append(f"| {TITLES[a]} (paper) | – | " + " | ".join(str(v) for v in row) + " |")
    return head + lines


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
    lines = [
        "| preset | method | seeds | success % | reward | steps | collisions / episode | updates in the run | updates to converge | updates to 80 % success |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in ("formation-5", "formation-15"):
        for a in ALGORITHMS:
            rs = pick(runs, a, p)
            if not rs:
                continue
            conv = [c for c in (convergence(r["curve"]) for r in rs) if c is not None]
            reach = [c for c in (updates_to_success(r["curve"]) for r in rs) if c is not None]
            converged = of_runs(conv, len(rs), "not converged")
            reached = of_runs(reach, len(rs), "not reached")
            lines.append(
                f"| {p} | {TITLES[a]} | {len(rs)} | {metric(rs, p, 'success_rate', 0)} | {metric(rs, p, 'mean_reward')} | "
                f"{metric(rs, p, 'mean_steps', 1)} | {metric(rs, p, 'collisions', 1)} | "
                f"{spread([r['updates'] for r in rs], 0)} | {converged} | "
                f"{reached} |"
            )
        for label, s in (
            (TITLES["scripted"], scripted.get(p)),
            ("random policy", scripted["random"].get(p)),
            ("stand-still policy", scripted["stay"].get(p)),
        ):
            if s:
                lines.append(
                    f"| {p} | {label} | – | {s['success_rate']:.0f} | {s['mean_reward']:.2f} | "
                    f"{s['mean_steps']:.1f} | {s['collisions']:.1f} | – | – | – |"
                )
    return lines


def robustness_table(runs: list[dict[str, Any]], scripted: dict[str, Any]) -> list[str]:
    lines = [
        "| trained on | evaluated on | method | seeds | success % | reward | steps |",
        "|---|---|---|---|---|---|---|",
    ]
    for src, targets in (
        ("formation-5", ("formation-10", "formation-10-6m")),
        ("containment-8", ("containment-10", "containment-10-6m")),
    ):
        for t in targets:
            for a in ALGORITHMS:
                rs = [r for r in pick(runs, a, src) if t in r["eval"]]
                if not rs:
                    continue
                if all(r["eval"][t] is None for r in rs):
                    lines.append(
                        f"| {src} | {t} | {TITLES[a]} | {len(rs)} | n/a: critics and heads sized for n = "
                        f"{rs[0]['n_agents']} | | |"
                    )
                    continue
                lines.append(
                    f"| {src} | {t} | {TITLES[a]} | {len(rs)} | {metric(rs, t, 'success_rate', 0)} | "
                    f"{metric(rs, t, 'mean_reward')} | {metric(rs, t, 'mean_steps', 1)} |"
                )
            for variant, v in ROBUST_VARIANTS.get(src, {}).items():
                rs = [r for r in pick(runs, "crl_cbam", src, variant) if t in r["eval"]]
                if rs:
                    said = ", ".join(f"{k} {x}" for k, x in v["hp"].items())
                    lines.append(
                        f"| {src} ({said}; there: {metric(rs, src, 'success_rate', 0)} %) | {t} | "
                        f"{TITLES['crl_cbam']} | {len(rs)} | {metric(rs, t, 'success_rate', 0)} | "
                        f"{metric(rs, t, 'mean_reward')} | {metric(rs, t, 'mean_steps', 1)} |"
                    )
            for label, s in (
                (TITLES["scripted"], scripted.get(t)),
                ("random policy", scripted["random"].get(t)),
                ("stand-still policy", scripted["stay"].get(t)),
            ):
                if s:
                    lines.append(
                        f"| – | {t} | {label} | – | {s['success_rate']:.0f} | {s['mean_reward']:.2f} | "
                        f"{s['mean_steps']:.1f} |"
                    )
    return lines


def ablation_table(runs: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| crl_cbam at formation-15 | seeds | success % | reward | steps | collisions / episode | final distance (m) |",
        "|---|---|---|---|---|---|---|",
    ]
    p = "formation-15"
    for variant, label in (
        ("", "full (CBAM + communication, own credit)"),
        ("no_cbam", "without CBAM"),
        ("no_comm", "without communication"),
        ("team_credit", "team credit (the team mean for every agent)"),
    ):
        rs = pick(runs, "crl_cbam", p, variant)
        if rs:
            lines.append(
                f"| {label} | {len(rs)} | {metric(rs, p, 'success_rate', 0)} | {metric(rs, p, 'mean_reward')} | "
                f"{metric(rs, p, 'mean_steps', 1)} | {metric(rs, p, 'collisions', 1)} | {metric(rs, p, 'final_distance')} |"
            )
    return lines


def speed_table(runs: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| algorithm | N | preset | runs | env steps per run | agent-steps/s (whole loop) | updates/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for a in ALGORITHMS:
        for p in ("containment-8", "containment-14", "formation-15"):
            rs = pick(runs, a, p)
            if rs:
                lines.append(
                    f"| {TITLES[a]} | {rs[0]['n_agents']} | {p} | {len(rs)} | {rs[0]['env_steps']} | "
                    f"{spread([r['agent_steps_per_s'] for r in rs], 0)} | "
                    f"{spread([r['updates'] / r['train_wall_s'] for r in rs], 1)} |"
                )
    return lines


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex="col")
    for row, p in enumerate(("formation-5", "formation-15")):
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
    """Issue 11's goals against what was measured, each figure from the runs."""
    lines = ["| goal | measured (crl_cbam, mean over seeds) | short by |", "|---|---|---|"]

    def mean(rs: list[dict[str, Any]], preset: str, key: str) -> float | None:
        vals = [r["eval"][preset][key] for r in rs if r["eval"].get(preset)]
        return statistics.fmean(vals) if vals else None

    for p, goal in (
        ("formation-5", 95),
        ("containment-8", 95),
        ("formation-15", 90),
        ("containment-14", 90),
    ):
        rs = pick(runs, "crl_cbam", p)
        m = mean(rs, p, "success_rate")
        if m is not None:
            lines.append(
                f"| at least {goal} % success on {p} | {m:.0f} % ({len(rs)} seed{'s' if len(rs) > 1 else ''}) | "
                f"{'met' if m >= goal else f'{goal - m:.0f} points'} |"
            )
        steps, ref = mean(rs, p, "mean_steps"), scripted.get(p)
        if steps is not None and ref:
            verdict = (
                "met" if steps <= ref["mean_steps"] else f"{steps - ref['mean_steps']:.1f} steps"
            )
            lines.append(
                f"| mean steps on {p} at or below the scripted controller's {ref['mean_steps']:.1f} | "
                f"{steps:.1f} | {verdict} |"
            )
    for src, targets in (
        ("formation-5", ("formation-10", "formation-10-6m")),
        ("containment-8", ("containment-10", "containment-10-6m")),
    ):
        for t in targets:
            m = mean(pick(runs, "crl_cbam", src), t, "success_rate")
            if m is not None:
                claim = "at least 80 %" if not t.endswith("6m") else "reported beside it"
                short = (
                    (f"{max(0.0, 80 - m):.0f} points" if m < 80 else "met")
                    if not t.endswith("6m")
                    else "–"
                )
                lines.append(f"| {claim} on {t}, zero-shot from {src} | {m:.0f} % | {short} |")
    for p in ("containment-8", "containment-14"):
        ours = mean(pick(runs, "crl_cbam", p), p, "success_rate")
        baselines = {
            a: mean(pick(runs, a, p), p, "success_rate") for a in ALGORITHMS if a != "crl_cbam"
        }
        others = {a: v for a, v in baselines.items() if v is not None}
        if ours is not None and others:
            best = max(others, key=lambda a: others[a])
            verdict = (
                "leads"
                if ours > others[best]
                else f"{TITLES[best]} leads by {others[best] - ours:.0f} points"
            )
            lines.append(
                f"| CRL-CBAM leads every baseline on {p} (success) | {ours:.0f} % against {TITLES[best]}'s "
                f"{others[best]:.0f} % | {verdict} |"
            )
    return lines


def write_section(doc: Path, table: str) -> None:
    section = f"{START}\n{table}\n{END}"
    text = doc.read_text() if doc.exists() else "# Benchmarks\n"
    if START in text and END in text:
        head, rest = text.split(START, 1)
        text = head + section + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n## Training loop (`make bench-learn`)\n\n" + section + "\n"
    doc.write_text(text)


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
        "### Against the goals of issue 11",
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
        (DOCS / "results.md").write_text(text)
        plot(runs, DOCS / "learning-curves.png")
        (DOCS / "results").mkdir(exist_ok=True)
        for run_budget, rs in [(budget, runs), *extra_runs.items()]:
            summary = {"meta": load(out, run_budget)[2], "scripted": scripted, "runs": rs}
            (DOCS / "results" / f"learn-b{run_budget or 'presets'}.json").write_text(
                json.dumps(summary, indent=1)
            )
        write_section(DOCS / "benchmarks.md", what + "\n\n" + "\n".join(speed))
    print(text)
    return text
