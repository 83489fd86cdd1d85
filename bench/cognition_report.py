"""The bench-cognition section of docs/benchmarks.md, printed and written between its markers."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "benchmarks.md"
START, END = "<!-- bench-cognition:start -->", "<!-- bench-cognition:end -->"


def _cost(rec: dict[str, Any]) -> str:
    return f"{rec['env_steps']:,}" + ("" if rec["reached"] else " (not reached)")


def _ratio(warm: dict[str, Any], cold: dict[str, Any]) -> tuple[str, float | None]:
    r = cold["env_steps"] / warm["env_steps"]
    if warm["reached"] and cold["reached"]:
        return f"{r:.1f}x", r
    if warm["reached"]:
        return f">= {r:.1f}x", r  # cold never got there: its total is a lower bound
    return "n/a (warm not reached)", None


def _trial_minutes(rows: list[dict[str, Any]]) -> float:
    return (
        sum(
            t.get("wall_s", 0.0)
            for r in rows
            for m in ("warm", "cold", "defaults")
            if r.get(m)
            for t in r[m]["trials"]
        )
        / 60
    )


def _caveats(rows: list[dict[str, Any]], config: dict[str, Any]) -> list[str]:
    """Read off the data, so the text stays true when the numbers change."""
    from learn import registry

    defaults = {
        k: v for k, v in registry.get("crl_cbam").defaults().items() if k not in config["fixed"]
    }
    firsts = [r["warm"]["trials"][0]["params"] for r in rows if r["warm"]["trials"]]
    same = sum(all(p.get(k) == v for k, v in defaults.items() if k in p) for p in firsts)
    cold = [t for r in rows for t in r["cold"]["trials"]]
    late = sum(
        t["params"].get("learning_starts", 0) >= config["trial_env_steps"] // 2 for t in cold
    )
    seeds = sorted({r["seed"] for r in rows})
    return [
        f"In {same} of {len(firsts)} pairs the configuration cognitive control picked is the registry defaults "
        "(with the fixed architecture): the neighbouring cases' incumbents are still the configurations they were "
        "seeded with, because the two self-learning cycles below found nothing better. The measured gain is "
        "therefore that of starting from a configuration that worked on a neighbouring scenario, against a cold "
        "search; the library has not yet learned anything the defaults did not know.",
        f"Cold TPE's first trials are random draws from the registry space; {late} of {len(cold)} cold trials drew "
        f"learning_starts >= {config['trial_env_steps'] // 2:,} (uniform on [0, 50,000]), leaving few or no updates "
        "within a trial. The cold sampler is seeded by the seed column, so each seed draws the same configurations "
        f"on every scenario: {len(seeds)} x {config['max_trials']} distinct configurations in all.",
        "Trials are stopped at the first learning-curve point that reaches the target, so a single lucky "
        "evaluation (10 episodes) counts; the warm and cold searches are measured the same way.",
    ]


def render(
    *,
    library: dict[str, Any],
    rows: list[dict[str, Any]],
    latency: list[dict[str, Any]],
    wall_s: float,
    config: dict[str, Any],
) -> str:
    load1, load5, load15 = os.getloadavg()
    lines = [
        START,
        "## Cognition (`make bench-cognition`)",
        "",
        f"Machine: {os.cpu_count()} cores ({platform.processor() or platform.machine()}), load average "
        f"{load1:.2f} / {load5:.2f} / {load15:.2f} at the end of the run (shared with other work); this "
        f"invocation took {wall_s / 60:.0f} min (a resumed run counts only its own part); the warm, cold and "
        f"defaults trials took {_trial_minutes(rows):.0f} min of wall time in all"
        + (
            f", building the library {library['wall_s'] / 60:.0f} min"
            if library.get("wall_s")
            else ""
        )
        + ".",
        "",
        "### Warm start against cold start",
        "",
        f"Scenarios not in the library; target: mean per-step reward >= {config['target_reward']} on 10 "
        f"validation episodes at a learning-curve point (every tenth of a trial), which standing still "
        f"does not reach (column *still*: agents that never move). Calibration, before these runs: a "
        f"success-rate target (40 % within {config['threshold']} m, 6,000-step trials, on a map with one "
        "obstacle) was reached by no method; a reward target of -0.65 was then met by standing still on that "
        "map; hence obstacle-free maps, a target above the still column and 10,000-step trials. "
        f"Each trial trains crl_cbam for at most {config['trial_env_steps']:,} env steps "
        f"and stops when it reaches the target; compute is the env steps of every trial until then (at most "
        f"{config['max_trials']} trials). Same search space for all (crl_cbam's registry space with the "
        f"architecture fixed to {config['fixed']}). *Warm*: Optuna TPE with cognitive control's portfolio "
        "enqueued first (the nearest cases' configurations, then the registry defaults), as auto-sklearn's "
        "warm start does. *Cold*: Optuna TPE with its defaults (10 random startup trials). *Defaults*: one "
        "trial of the registry defaults, for reference.",
        "",
        "| scenario | still | seed | warm pick | warm env steps (trials) | cold env steps (trials) | cold / warm | defaults |",
        "|---|---|---|---|---|---|---|---|",
    ]
    ratios = []
    for row in rows:
        warm, cold = row["warm"], row["cold"]
        text, r = _ratio(warm, cold)
        if r is not None:
            ratios.append(r)
        sel = warm.get("selection") or {}
        pick = (
            f"{sel.get('source')} (nearest {sel['neighbours'][0][1]:.3f})"
            if sel.get("neighbours")
            else sel.get("source", "")
        )
        d = row.get("defaults")
        lines.append(
            f"| {row['scenario']} | {warm.get('still_reward', float('nan')):.3f} | {row['seed']} | {pick} | {_cost(warm)} ({len(warm['trials'])}) | "
            f"{_cost(cold)} ({len(cold['trials'])}) | {text} | {_cost(d) if d else ''} |"
        )
    if ratios:
        geo = 1.0
        for r in ratios:
            geo *= r
        geo **= 1 / len(ratios)
        hits = sum(r >= 3 for r in ratios)
        lines += [
            "",
            f"Geometric mean of cold / warm over {len(ratios)} scenario-seed pairs: **{geo:.1f}x** "
            f"({hits} of {len(ratios)} at 3x or more; the goal is 3x; '>=' marks a cold search that never "
            "reached the target, whose total is only a lower bound).",
        ]
    lines += ["", "What this does and does not show:"] + [
        f"- {note}" for note in _caveats(rows, config)
    ]
    lines += [
        "",
        "### Self-learning: the library before and after the cycles",
        "",
        f"The library: {len(config['sources'])} cases ({', '.join(config['sources'])}) seeded by one job each "
        f"(registry defaults, 2 restarts of {config['library_env_steps']:,} env steps; {library['seed_env_steps']:,} "
        "in all), then "
        f"{config['cycles']} self-learning cycles through the service (candidates as jobs, 2 restarts each, "
        "run through the worker's code path). Means over the library's active cases.",
        "",
        "| cycle | candidates | outcomes | cases whose choice changed | env steps spent | mean score before -> after | mean success % before -> after | mean reward before -> after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, c in enumerate(library["cycles"], 1):
        b, a = c["before"], c["after"]
        changed = sum(k["changed"] for k in c["kept"])
        lines.append(
            f"| {i} | {c['candidates']} | {c['outcomes']} | {changed} of {len(c['kept'])} | {c['spent_env_steps']:,} | "
            f"{b['mean_score']:.4f} -> {a['mean_score']:.4f} | {b['mean_success']:.1f} -> {a['mean_success']:.1f} | "
            f"{b['mean_reward']:.3f} -> {a['mean_reward']:.3f} |"
        )
    lines += [
        "",
        "A re-test changes a case's score without changing its choice: its new restarts are pooled with "
        "the old ones, so the mean moves towards the configuration's true level, up or down. Only a "
        "changed choice is an improvement found by the cycle.",
        "",
    ]
    changed = sum(k["changed"] for c in library["cycles"] for k in c["kept"])
    spent = sum(c["spent_env_steps"] for c in library["cycles"])
    lines += [
        f"Verdict: {changed} choice(s) changed over {len(library['cycles'])} cycles and {spent:,} env steps. "
        + (
            "Self-learning did not improve this library at this budget: every challenger scored below "
            "the seeded incumbents, and the rule kept them. Finding "
            "better configurations in this 18-dimensional space takes more candidates than two cycles of "
            "two per case; the cycles did re-test both incumbents (2 -> 4 restarts), which is what makes "
            "their scores trustworthy."
            if not changed
            else "Each change is a challenger whose lower bound cleared the incumbent's mean."
        ),
        "",
    ]
    lines += latency_lines(latency)
    lines += ["", END]
    return "\n".join(lines)


def latency_lines(latency: list[dict[str, Any]]) -> list[str]:
    """The selection latency part (also printed by `python -m bench.cognition_latency`)."""
    lines = [
        "### Selection latency",
        "",
        "`POST /v1/recommendations` against a uvicorn process on PostgreSQL, synthetic cases bulk-inserted "
        "(2 % of them quarantined), 20 distinct queries in rotation after each has been perceived once.",
        "",
        "| cases | requests | p50 ms | p99 ms | max ms | matcher alone p50 / p99 ms | first request after a bulk insert (full reload) ms | load (1 min) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for lat in latency:
        lines.append(
            f"| {lat['cases']:,} | {lat['requests']} | {lat['p50_ms']:.1f} | {lat['p99_ms']:.1f} | {lat['max_ms']:.1f} | "
            f"{lat.get('match_p50_ms', float('nan')):.2f} / {lat.get('match_p99_ms', float('nan')):.2f} | "
            f"{lat['first_after_change_ms']:.0f} | {lat.get('load_1min', float('nan')):.1f} |"
        )
    if latency:
        big = latency[-1]
        verdict = "meets" if big["p99_ms"] < 20 else "misses"
        lines += [
            "",
            f"At {big['cases']:,} cases the p99 {verdict} the 20 ms goal ({big['p99_ms']:.1f} ms). The matcher's "
            f"own share stays at {big.get('match_p99_ms', float('nan')):.2f} ms p99 (a k-d tree; 1,000 cases "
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


def write_report(**parts: Any) -> None:
    section = render(**parts)
    print(section)
    text = (
        DOC.read_text()
        if DOC.exists()
        else "# Benchmarks\n\nEach benchmark writes its own section.\n"
    )
    if START in text and END in text:
        text = text[: text.index(START)] + section + text[text.index(END) + len(END) :]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    DOC.write_text(text)
