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


def render(*, library: dict[str, Any], rows: list[dict[str, Any]], latency: list[dict[str, Any]], wall_s: float,
           config: dict[str, Any]) -> str:
    load1, load5, load15 = os.getloadavg()
    lines = [START, "## Cognition (`make bench-cognition`)", "",
             f"Machine: {os.cpu_count()} cores ({platform.processor() or platform.machine()}), load average "
             f"{load1:.2f} / {load5:.2f} / {load15:.2f} at the end of the run (shared with other work); this "
             f"invocation took {wall_s / 60:.0f} min (a resumed run counts only its own part).", "",
             "### Warm start against cold start", "",
             f"Scenarios not in the library; target: mean per-step reward >= {config['target_reward']} on 10 "
             f"validation episodes at a learning-curve point (every tenth of a trial), which standing still "
             f"does not reach (column *still*). A success-rate target (40 % within {config['threshold']} m in "
             "6,000 env steps) was tried first and no method reached it on the first scenario. "
             f"Each trial trains crl_cbam for at most {config['trial_env_steps']:,} env steps "
             f"and stops when it reaches the target; compute is the env steps of every trial until then (at most "
             f"{config['max_trials']} trials). Same search space for all (crl_cbam's registry space with the "
             f"architecture fixed to {config['fixed']}). *Warm*: Optuna TPE with cognitive control's portfolio "
             "enqueued first (the nearest cases' configurations, then the registry defaults), as auto-sklearn's "
             "warm start does. *Cold*: Optuna TPE with its defaults (10 random startup trials). *Defaults*: one "
             "trial of the registry defaults, for reference.", "",
             "| scenario | still | seed | warm pick | warm env steps (trials) | cold env steps (trials) | cold / warm | defaults |",
             "|---|---|---|---|---|---|---|---|"]
    ratios = []
    for row in rows:
        warm, cold = row["warm"], row["cold"]
        text, r = _ratio(warm, cold)
        if r is not None:
            ratios.append(r)
        sel = warm.get("selection") or {}
        pick = f"{sel.get('source')} (nearest {sel['neighbours'][0][1]:.3f})" if sel.get("neighbours") else sel.get("source", "")
        d = row.get("defaults")
        lines.append(f"| {row['scenario']} | {warm.get('still_reward', float('nan')):.3f} | {row['seed']} | {pick} | {_cost(warm)} ({len(warm['trials'])}) | "
                     f"{_cost(cold)} ({len(cold['trials'])}) | {text} | {_cost(d) if d else ''} |")
    if ratios:
        geo = 1.0
        for r in ratios:
            geo *= r
        geo **= 1 / len(ratios)
        hits = sum(r >= 3 for r in ratios)
        lines += ["", f"Geometric mean of cold / warm over {len(ratios)} scenario-seed pairs: **{geo:.1f}x** "
                      f"({hits} of {len(ratios)} at 3x or more; the goal is 3x)."]
    lines += ["", "### Self-learning improves the library", "",
              f"The library: {len(config['sources'])} cases ({', '.join(config['sources'])}) seeded by one job each "
              f"(registry defaults, 2 restarts of {config['library_env_steps']:,} env steps; {library['seed_env_steps']:,} "
              "in all), then "
              f"{config['cycles']} self-learning cycles through the service (candidates as jobs, 2 restarts each, "
              "run through the worker's code path). Means over the library's active cases.", "",
              "| cycle | candidates | outcomes | cases whose choice changed | env steps spent | mean score before -> after | mean success % before -> after | mean reward before -> after |",
              "|---|---|---|---|---|---|---|---|"]
    for i, c in enumerate(library["cycles"], 1):
        b, a = c["before"], c["after"]
        changed = sum(k["changed"] for k in c["kept"])
        lines.append(f"| {i} | {c['candidates']} | {c['outcomes']} | {changed} of {len(c['kept'])} | {c['spent_env_steps']:,} | "
                     f"{b['mean_score']:.4f} -> {a['mean_score']:.4f} | {b['mean_success']:.1f} -> {a['mean_success']:.1f} | "
                     f"{b['mean_reward']:.3f} -> {a['mean_reward']:.3f} |")
    lines += ["", "A re-test changes a case's score without changing its choice: its new restarts are pooled with "
              "the old ones, so the mean moves towards the configuration's true level, up or down. Only a "
              "changed choice is an improvement found by the cycle.", "", "### Selection latency", "",
              "`POST /v1/recommendations` against a uvicorn process on PostgreSQL, synthetic cases bulk-inserted "
              "(2 % of them quarantined), 20 distinct queries in rotation after each has been perceived once.", "",
              "| cases | requests | p50 ms | p99 ms | max ms | first request after the library changed (matrix reload) ms |",
              "|---|---|---|---|---|---|"]
    for r in latency:
        lines.append(f"| {r['cases']:,} | {r['requests']} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} | "
                     f"{r['first_after_change_ms']:.0f} |")
    lines += ["", END]
    return "\n".join(lines)


def write_report(**parts: Any) -> None:
    section = render(**parts)
    print(section)
    text = DOC.read_text() if DOC.exists() else "# Benchmarks\n\nEach benchmark writes its own section.\n"
    if START in text and END in text:
        text = text[: text.index(START)] + section + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n" + section + "\n"
    DOC.write_text(text)
