"""A self-learning cycle end to end: API and a real worker process on PostgreSQL and Redis."""

from __future__ import annotations

import httpx
import pytest

from tests.conftest import TINY_HP, Stack, wait_for

pytestmark = pytest.mark.e2e

SCENARIO = {
    "task": {"kind": "formation", "n_agents": 3, "n_landmarks": 1},
    "environment": {"map_size": 2.0, "n_obstacles": 0, "seed": 0},
}


def test_a_cycle_trains_candidates_as_jobs_and_records_what_it_kept(stack: Stack) -> None:
    api = stack.url
    job = httpx.post(
        f"{api}/v1/jobs",
        json={
            **SCENARIO,
            "hyperparameters": TINY_HP,
            "budget": {"env_steps": 300},
            "restarts": 1,
            "eval_episodes": 3,
        },
        timeout=30,
    ).json()
    done = wait_for(
        lambda: (
            (j := httpx.get(f"{api}/v1/jobs/{job['id']}", timeout=10).json())["status"]
            in ("succeeded", "failed")
            and j
        ),
        240,
        0.3,
        "the online job",
    )
    assert done["status"] == "succeeded", stack.log("worker")[-3000:]
    case_id = done["result"]["case"]["id"]

    plan = {
        "budget": {"env_steps": 1200},
        "restarts": 2,
        "cases": 1,
        "candidates_per_case": 2,
        "fixed_hyperparameters": TINY_HP,
        "eval_episodes": 3,
    }
    resp = httpx.post(f"{api}/v1/self-learning/runs", json=plan, timeout=60)
    assert resp.status_code == 202, resp.text
    cycle = resp.json()
    assert cycle["status"] == "running" and [s["case_id"] for s in cycle["sampled"]] == [case_id]
    assert [t["source"] for t in cycle["tried"]][0] == "retest" and len(cycle["tried"]) == 2
    assert httpx.post(f"{api}/v1/self-learning/runs", json=plan, timeout=30).status_code == 409

    # Nobody closes it but the worker that finishes the last candidate run.
    closed = wait_for(
        lambda: (
            (c := httpx.get(f"{api}/v1/self-learning/runs/{cycle['id']}", timeout=10).json())[
                "status"
            ]
            != "running"
            and c
        ),
        300,
        0.5,
        "the cycle to close",
    )
    assert closed["status"] == "succeeded", (closed, stack.log("worker")[-3000:])
    assert all(
        t["job_status"] == "succeeded" and t["outcome"] and t["reason"] for t in closed["tried"]
    )
    assert closed["tried"][0]["outcome"] == "retested"
    # The spend is what the candidates' runs trained: the stop rule may end a run before its
    # 300-step share once it matches the incumbent, so it is at most the budget, not always all.
    trained = [
        r["env_steps"]
        for t in closed["tried"]
        for r in httpx.get(f"{api}/v1/jobs/{t['job_id']}", timeout=10).json()["progress"]["runs"]
    ]
    assert len(trained) == 2 * 2 and all(0 < s <= 300 for s in trained)
    assert closed["spent_env_steps"] == sum(trained) <= plan["budget"]["env_steps"]
    [kept] = closed["kept"]
    assert kept["case_id"] == case_id and kept["why"]
    # Kept: the re-test's two restarts pooled with the first one; replaced: the challenger's two.
    assert kept["after"]["restarts"] == (2 if kept["changed"] else 3)

    results = httpx.get(f"{api}/v1/cases/{case_id}/results", timeout=10).json()["items"]
    assert len(results) == 3 and {r["provenance"]["purpose"] for r in results[1:]} == {
        "self_learning"
    }
    assert all(r["provenance"]["proposal"]["cycle_id"] == cycle["id"] for r in results[1:])
    case = httpx.get(f"{api}/v1/cases/{case_id}", timeout=10).json()
    assert case["revisited_at"] is not None
    listed = httpx.get(f"{api}/v1/self-learning/runs", timeout=10).json()
    assert listed["items"][0]["id"] == cycle["id"]
