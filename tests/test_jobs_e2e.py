"""The job path end to end on PostgreSQL + Redis with real API and worker processes."""

from __future__ import annotations

import httpx
import pytest

from tests.conftest import TINY_HP, Stack, wait_for

pytestmark = pytest.mark.e2e


def tiny_job(**extra) -> dict:
    body = {
        "task": {"kind": "formation", "n_agents": 5, "n_landmarks": 1},
        "environment": {"map_size": 3.0, "n_obstacles": 2, "seed": 0},
        "algorithm": "auto",
        "hyperparameters": TINY_HP,
        "budget": {"env_steps": 600},
        "restarts": 2,
        "eval_episodes": 5,
    }
    body.update(extra)
    return body


def job_state(stack: Stack, job_id: str) -> dict:
    return httpx.get(f"{stack.url}/v1/jobs/{job_id}", timeout=10).json()


def test_submit_runs_succeeds_and_files_a_case(stack: Stack) -> None:
    resp = httpx.post(f"{stack.url}/v1/jobs", json=tiny_job(), timeout=30)
    assert resp.status_code == 202, resp.text
    job = resp.json()
    assert job["status"] == "queued"
    sel = job["selection"]
    assert sel["algorithm"] == "crl_cbam" and sel["source"] == "default"
    assert sel["user_overrides"] == sorted(TINY_HP)
    assert resp.headers["location"] == f"/v1/jobs/{job['id']}"

    seen = set()

    def finished() -> dict | None:
        j = job_state(stack, job["id"])
        seen.add(j["status"])
        return j if j["status"] in ("succeeded", "failed", "cancelled") else None

    done = wait_for(finished, 240, 0.2, "the job to finish")
    assert done["status"] == "succeeded", (done["error"], stack.log("worker")[-3000:])
    assert "running" in seen
    result = done["result"]
    assert [r["restart"] for r in result["restarts"]] == [0, 1]
    assert len({r["seed"] for r in result["restarts"]}) == 2
    for r in result["restarts"]:
        assert r["episodes"] == 5 and 0 <= r["success_rate"] <= 100 and 0 < r["mean_steps"] <= 80
        assert r["mean_reward"] < 0 and r["collisions"] >= 0
    assert set(result["aggregate"]) >= {"success_rate", "mean_steps", "mean_reward", "collisions"}
    assert done["progress"]["fraction"] == 1.0
    assert result["case"]["outcome"] == "first"

    # The case is in the library, with this job's choice and outcome.
    cases = httpx.get(f"{stack.url}/v1/cases", timeout=10).json()
    case = next(c for c in cases["items"] if c["id"] == result["case"]["id"])
    assert case["algorithm"] == "crl_cbam" and case["restarts"] == 2
    assert case["spec"]["hash"] == done["spec"]["hash"]

    # The trained weights download and load into a policy that evaluates.
    blob = httpx.get(f"{stack.url}/v1/policies/{result['policy_id']}/checkpoint", timeout=30)
    assert blob.status_code == 200 and blob.headers["content-type"] == "application/octet-stream"
    from learn.training import evaluate, load_policy
    from sim import preset

    res, _ = evaluate(load_policy(blob.content), preset("formation-5"), 3)
    assert res.episodes == 3

    # The worker recorded a validation episode of the policy and drew it.
    from sim.episode import load_episode

    pid = result["policy_id"]
    ep = httpx.get(f"{stack.url}/v1/policies/{pid}/episode", timeout=30)
    assert ep.status_code == 200 and ep.headers["content-type"] == "application/x-npz"
    rec = load_episode(ep.content)
    assert rec.spec == preset("formation-5") and rec.pos.shape[1:] == (5, 2)
    assert 2 <= len(rec.pos) <= 81 and len(rec.actions) == len(rec.pos) - 1
    png = httpx.get(f"{stack.url}/v1/policies/{pid}/trajectory.png", timeout=30)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content.startswith(b"\x89PNG\r\n\x1a\n")
    svg = httpx.get(f"{stack.url}/v1/policies/{pid}/trajectory.svg", timeout=30)
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    assert b"<svg" in svg.content[:2000]
    assert (
        httpx.get(f"{stack.url}/v1/policies/{'0' * 32}/trajectory.png", timeout=10).status_code
        == 404
    )

    curves = httpx.get(f"{stack.url}/v1/jobs/{job['id']}/curves", timeout=10).json()
    assert all(len(r["curve"]) >= 1 for r in curves["restarts"])

    # The same scenario again: cognitive control now finds the case.
    again = httpx.post(
        f"{stack.url}/v1/jobs",
        json=tiny_job(hyperparameters=None, budget={"env_steps": 100}),
        timeout=30,
    ).json()
    assert again["selection"]["source"] == "case"
    assert again["selection"]["neighbours"][0]["case_id"] == case["id"]
    assert again["selection"]["neighbours"][0]["distance"] == 0.0
    httpx.post(f"{stack.url}/v1/jobs/{again['id']}/cancel", timeout=10)


def test_cancel_a_running_job(stack: Stack) -> None:
    job = httpx.post(
        f"{stack.url}/v1/jobs", json=tiny_job(budget={"env_steps": 200000}, restarts=1), timeout=30
    ).json()
    wait_for(
        lambda: job_state(stack, job["id"])["progress"]["env_steps"] > 0,
        120,
        0.2,
        "training to start",
    )
    resp = httpx.post(f"{stack.url}/v1/jobs/{job['id']}/cancel", timeout=10)
    assert resp.status_code == 200 and resp.json()["cancel_requested"]
    done = wait_for(
        lambda: (
            (j := job_state(stack, job["id"]))["status"] in ("cancelled", "failed", "succeeded")
            and j
        ),
        60,
        0.3,
        "the cancel to land",
    )
    assert done["status"] == "cancelled"
    assert done["progress"]["runs"][0]["status"] == "cancelled"
    assert done["progress"]["env_steps"] < 200000


def test_list_jobs_newest_first_and_paginated(stack: Stack) -> None:
    ids = [
        httpx.post(
            f"{stack.url}/v1/jobs", json=tiny_job(budget={"env_steps": 100}, restarts=1), timeout=30
        ).json()["id"]
        for _ in range(3)
    ]
    page = httpx.get(f"{stack.url}/v1/jobs", params={"limit": 2}, timeout=10).json()
    assert [j["id"] for j in page["items"]] == ids[::-1][:2]
    assert page["total"] >= 3
    page2 = httpx.get(f"{stack.url}/v1/jobs", params={"limit": 2, "offset": 2}, timeout=10).json()
    assert page2["items"][0]["id"] != page["items"][-1]["id"]
    for i in ids:
        httpx.post(f"{stack.url}/v1/jobs/{i}/cancel", timeout=10)


def test_readyz_and_registry(stack: Stack) -> None:
    r = httpx.get(f"{stack.url}/readyz", timeout=10)
    assert r.status_code == 200 and r.json() == {
        "status": "ready",
        "database": True,
        "broker": True,
    }
    algos = httpx.get(f"{stack.url}/v1/algorithms", timeout=10).json()["items"]
    crl = next(a for a in algos if a["name"] == "crl_cbam")
    lr = next(p for p in crl["space"] if p["name"] == "lr")
    assert lr["type"] == "float" and lr["log"] and lr["low"] < lr["default"] < lr["high"]
