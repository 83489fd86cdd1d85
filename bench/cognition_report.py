"""The selection-latency part of the bench-cognition section of docs/benchmarks.md.

The other parts of `make bench-cognition` write their own sections: bench.transfer (warm start
and the library's pick against scratch and cold TPE, on success) and bench.self_learning (a
seeded library and the cycles that improve it).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from bench.sections import host, write_section

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "benchmarks.md"
START, END = "<!-- bench-cognition:start -->", "<!-- bench-cognition:end -->"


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


def write_report(latency: list[dict[str, Any]], note: str = "") -> None:
    load1, load5, load15 = os.getloadavg()
    lines = [
        f"Machine: {host()}, load "
        f"average {load1:.2f} / {load5:.2f} / {load15:.2f} at the end of the run; measured "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. The warm start and the library's "
        "pick on success are the Policy transfer section (`make bench-transfer`); self-learning on "
        "success is its own section (`make bench-self-learning`); `make bench-cognition` runs all "
        "three.",
        "",
        *latency_lines(latency),
    ]
    if note:
        lines += ["", note]
    text = "\n".join(lines)
    print(text)
    write_section(DOC, START, END, text, "Cognition (`make bench-cognition`)")
