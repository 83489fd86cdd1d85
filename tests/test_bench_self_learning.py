"""make bench-self-learning's report: a changed choice is counted and shown with its gain, an
unchanged one is not, and the section names the host and load it was measured on."""

from __future__ import annotations

import os
from typing import Any

from bench.self_learning import render


def _case(case: str, scenario: str, best: str, success: float, warm: bool) -> dict[str, Any]:
    return {
        "case": case,
        "scenario": scenario,
        "algorithm": "crl_cbam",
        "differs_from_defaults": {},
        "warm_start": {"policy_id": "p1"} if warm else None,
        "best_result": best,
        "score": success / 100,
        "lower": success / 100 - 0.1,
        "restarts": 4,
        "success": success,
        "steps": 40.0,
    }


def _result() -> dict[str, Any]:
    before = [
        _case("a", "formation-10", "r1", 20.0, False),
        _case("b", "formation-5", "r2", 90.0, False),
    ]
    after = [
        _case("a", "formation-10", "r3", 75.0, True),
        _case("b", "formation-5", "r2", 90.0, False),
    ]
    tried = [
        {
            "case_id": "a",
            "source": "transfer",
            "why": "the incumbent's configuration fine-tuned from case b's policy",
            "outcome": "replaced_incumbent",
            "job_status": "succeeded",
            "reason": "challenger clears the incumbent's mean",
            "success": {"mean": 75.0, "min": 70.0, "max": 80.0},
        },
        {
            "case_id": "b",
            "source": "transfer",
            "why": "fine-tuned from case a's policy",
            "outcome": "kept_incumbent",
            "job_status": "succeeded",
            "reason": "does not beat the incumbent's mean",
        },
    ]
    return {
        "seeded": {"library": before, "env_steps": 240_000},
        "cycles": [{"id": "c1", "before": before, "after": after, "cycle": {"tried": tried}}],
        "cycle_env_steps": 120_000,
        "wall_s": 600.0,
        "config": {
            "presets": ["formation-5", "formation-10"],
            "env_steps": 30_000,
            "seed_restarts": 4,
            "cycle_restarts": 2,
            "candidates_per_case": 1,
            "eval_episodes": 30,
            "worker_concurrency": 2,
            "cores": 2,
        },
    }


def test_the_report_counts_changed_choices_and_their_gain() -> None:
    text = render(_result())
    assert "Choices changed: **1 of 2**" in text
    row = next(line for line in text.splitlines() if line.startswith("| formation-10 |"))
    assert "transfer: 75 % (70 to 80), replaced_incumbent" in row
    assert "crl_cbam defaults, fine-tuned" in row and row.endswith("| 75 % | +55 points |")
    kept = next(line for line in text.splitlines() if line.startswith("| formation-5 |"))
    assert "| unchanged | 90 % | +0 points |" in kept
    assert "transfer: –, kept_incumbent" in kept  # no success figure recorded: a dash, not 0
    assert "mean success over the cases 55 % -> 82 %" in text


def test_importing_the_bench_leaves_the_settings_alone() -> None:
    # The bench points the process at its own database only when it runs (main), so the suite's
    # settings hold beside it.
    assert "cogrl_bench_self_learning" not in os.environ.get("DATABASE_URL", "")


def test_the_report_names_the_host_and_load_it_was_measured_on() -> None:
    result = _result()
    assert "Observation version" not in render(result)  # older results kept neither field
    assert "load average" not in render(result)
    result["config"] |= {"host": "AMD EPYC (avx2), 2 cores", "observation": 2}
    result["load"] = 0.31
    text = render(result)
    assert text.startswith("Observation version 2, on AMD EPYC (avx2), 2 cores. A library of 2")
    assert "processes, load average 0.31 when it began." in text
