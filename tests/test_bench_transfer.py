"""make bench-transfer's table: runs of an earlier observation version stay in the table marked
as such, and no ratio is drawn between runs of two versions (another observation is another
learner); runs of one version still give their ratio."""

from __future__ import annotations

import importlib
import os
from types import ModuleType
from typing import Any


def _transfer() -> ModuleType:
    # The bench points the process at its own database when imported: keep the suite's settings.
    saved = dict(os.environ)
    try:
        return importlib.import_module("bench.transfer")
    finally:
        os.environ.clear()
        os.environ.update(saved)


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


def test_an_older_observations_runs_are_marked_and_not_compared_with_todays() -> None:
    bt = _transfer()
    now = bt.OBSERVATION_VERSION
    records = [
        *(_run("scratch", s, 30_000, now) for s in (0, 1, 2)),
        *(_run("transfer", s, 6_000, now) for s in (0, 1, 2)),
        *(_run("pick", s, 6_000, now) for s in (0, 1, 2)),
        *(_run("tpe", s, 400_000, None) for s in (0, 1, 2)),  # written before the field: 1's
    ]
    row = next(
        line for line in bt.table(records, {}).splitlines() if line.startswith("| formation-7")
    )
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert "(observation 1)" in cells[4] and "(observation" not in cells[1] + cells[2] + cells[3]
    assert cells[5] == "5.0x"  # scratch / transfer, both today's
    assert cells[6] == "—"  # tpe (observation 1) / pick (today's)
