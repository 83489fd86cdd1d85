"""make bench-warm-start's table: runs of an earlier observation version stay in the table marked
as such, and no ratio is drawn between runs of two versions (another observation is another
learner); runs of one version still give their ratio. Records from before the rename, whose
warm-start arm was called "transfer", count as the warm-start arm."""

from __future__ import annotations

import os
from typing import Any

import bench.warm_start as bench_ws


def _run(arm: str, seed: int, env_steps: int, observation: int | None) -> dict[str, Any]:
    record: dict[str, Any] = {
        "target": "formation-7",
        "arm": arm,
        "seed": seed,
        "reached": True,
        "env_steps": env_steps,
    }
    if observation is not None:
        record["observation"] = observation
    return record


def _row(records: list[dict[str, Any]]) -> list[str]:
    table = bench_ws.table(records, {}).splitlines()
    assert "| scenario | scratch (per seed) | warm start (per seed) |" in table[2]
    row = next(line for line in table if line.startswith("| formation-7"))
    return [c.strip() for c in row.strip("|").split("|")]


def test_an_older_observations_runs_are_marked_and_not_compared_with_todays() -> None:
    now = bench_ws.OBSERVATION_VERSION
    cells = _row(
        [
            *(_run("scratch", s, 30_000, now) for s in (0, 1, 2)),
            *(_run("warm_start", s, 6_000, now) for s in (0, 1, 2)),
            *(_run("pick", s, 6_000, now) for s in (0, 1, 2)),
            *(_run("tpe", s, 400_000, None) for s in (0, 1, 2)),  # written before the field: 1's
        ]
    )
    assert "(observation 1)" in cells[4] and "(observation" not in cells[1] + cells[2] + cells[3]
    assert cells[5] == "5.0x"  # scratch / warm start, both today's
    assert cells[6] == "—"  # tpe (observation 1) / pick (today's)


def test_a_record_of_the_transfer_arm_counts_as_the_warm_start() -> None:
    now = bench_ws.OBSERVATION_VERSION
    cells = _row(
        [
            *(_run("scratch", s, 30_000, now) for s in (0, 1)),
            *(_run("transfer", s, 3_000, now) for s in (0, 1)),
        ]
    )
    assert cells[2].startswith("3,000, 3,000") and cells[5] == "10.0x"
    assert bench_ws.current({"arm": "pick", "same_as": "transfer"})["same_as"] == "warm_start"


def test_importing_the_bench_leaves_the_settings_alone() -> None:
    assert bench_ws.LIBRARY_DB not in os.environ.get("DATABASE_URL", "")
