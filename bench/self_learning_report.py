"""The docs/benchmarks.md section of `make bench-self-learning`, from the bench's saved result."""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Any

from bench.sections import write_section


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
    head = "| case | seeded choice | success seeded | " + " | ".join(
        f"cycle {i + 1} candidate (success, outcome)" for i in range(len(cycles))
    )
    lines += [
        head + " | choice after | success after | gain |",
        "|---|---|---|" + "---|" * len(cycles) + "---|---|---|",
    ]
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
        lines.append(
            f"| {before['scenario']} | {_choice(before)} | {_pct(before['success'])} | "
            + " | ".join(cells)
            + f" | {_choice(after) if moved else 'unchanged'} | {_pct(after['success'])} | "
            f"{gain:+.0f} points |"
        )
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


def write_report(result: dict[str, Any], doc: Path, start: str, end: str) -> None:
    text = render(result)
    print(text)
    write_section(doc, start, end, text, "Self-learning on success (`make bench-self-learning`)")
