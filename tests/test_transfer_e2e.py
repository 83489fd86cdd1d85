"""Policy transfer end to end with real API and worker processes on PostgreSQL and Redis: a job on
a new team size starts from the policy a neighbouring case's job trained, the worker loads those
weights, and the case page draws the lineage."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
import torch

from tests.conftest import TINY_HP, Stack, new_stack, wait_for

pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Its own database: the library starts empty, so the only neighbour is the first job's case."""
    with new_stack(tmp_path_factory.mktemp("transfer")) as s:
        s.start_api()
        s.start_worker()
        yield s


def finished(stack: Stack, job_id: str) -> dict:
    def done() -> dict | None:
        j = httpx.get(f"{stack.url}/v1/jobs/{job_id}", timeout=10).json()
        return j if j["status"] in ("succeeded", "failed", "cancelled") else None

    job = wait_for(done, 240, 0.3, f"job {job_id} to finish")
    assert job["status"] == "succeeded", (job["error"], stack.log("worker")[-3000:])
    return job


def weights(stack: Stack, policy_id: str) -> dict[str, torch.Tensor]:
    from learn.files import read_policy

    blob = httpx.get(f"{stack.url}/v1/policies/{policy_id}/checkpoint", timeout=30)
    assert blob.status_code == 200
    return read_policy(blob.content)["state_dict"]


def test_a_new_team_size_starts_from_the_neighbours_policy(stack: Stack) -> None:
    # No update within the budget and the last weights kept: a run that starts from a policy
    # ends with that policy's weights, to the bit, and one that does not ends elsewhere.
    frozen = {**TINY_HP, "learning_starts": 50_000, "keep_best": False}
    common = {"algorithm": "crl_cbam", "restarts": 1, "eval_episodes": 3}
    first = httpx.post(
        f"{stack.url}/v1/jobs",
        json={
            **common,
            "preset": "formation-5",
            "hyperparameters": {**TINY_HP, "learning_starts": 100},
            "budget": {"env_steps": 600},
            "warm_start": "never",
        },
        timeout=30,
    ).json()
    assert first["selection"]["warm_start"] is None
    source = finished(stack, first["id"])
    source_policy = source["result"]["policy_id"]

    body = {
        **common,
        "task": {"kind": "formation", "n_agents": 7, "n_landmarks": 1},
        "hyperparameters": frozen,
        "budget": {"env_steps": 200},
    }
    resp = httpx.post(f"{stack.url}/v1/jobs", json=body, timeout=30)
    assert resp.status_code == 202, resp.text
    sel = resp.json()["selection"]
    assert sel["warm_start"]["policy_id"] == source_policy
    assert sel["warm_start"]["case_id"] == source["result"]["case"]["id"]
    assert sel["warm_start"]["source"] == "case" and sel["warm_start_mode"] == "auto"
    tuned = finished(stack, resp.json()["id"])
    # The case page of the new scenario draws where its policy came from.
    case_id = tuned["result"]["case"]["id"]
    html = httpx.get(f"{stack.url}/cases/{case_id}", timeout=10).text
    assert 'id="lineage"' in html and source_policy[:12] in html
    assert f"/jobs/{first['id']}" in html and f"/cases/{source['result']['case']['id']}" in html
    assert "which was trained from random weights" in html
    job_html = httpx.get(f"{stack.url}/jobs/{tuned['id']}", timeout=10).text
    assert 'id="warm-start"' in job_html and source_policy[:12] in job_html

    # The same job told to start from random weights ends elsewhere.
    cold = finished(
        stack,
        httpx.post(f"{stack.url}/v1/jobs", json={**body, "warm_start": "never"}, timeout=30).json()[
            "id"
        ],
    )

    start, after, scratch = (
        weights(stack, source_policy),
        weights(stack, tuned["result"]["policy_id"]),
        weights(stack, cold["result"]["policy_id"]),
    )
    assert all(torch.equal(start[k], after[k]) for k in start)
    assert not all(torch.equal(start[k], scratch[k]) for k in start)


def test_a_policy_that_already_solves_the_scenario_is_recalled_without_training(
    stack: Stack,
) -> None:
    """The stop rule through the real worker: a job on a scenario that a few hundred env steps
    solve stops on its target, confirmed; a second job on the same scenario starts from its
    policy, which meets the target on the same confirmation episodes, so no restart trains and
    the result is filed as a case result that says it was recalled."""
    easy = {
        "task": {"kind": "formation", "n_agents": 2, "success_threshold": 1.0},
        "environment": {"map_size": 1.5, "n_obstacles": 0},
        "algorithm": "crl_cbam",
        "hyperparameters": TINY_HP,
        "target": {"success_rate": 80},
        "eval_episodes": 3,
    }
    first = httpx.post(
        f"{stack.url}/v1/jobs",
        json={**easy, "budget": {"env_steps": 2000}, "warm_start": "never"},
        timeout=30,
    )
    assert first.status_code == 202, first.text
    assert first.json()["selection"]["budget"]["cap"] == 2000
    trained = finished(stack, first.json()["id"])
    stop = trained["result"]["restarts"][0]["stop"]
    assert stop["reason"] == "target_met" and stop["env_steps"] < 2000, stop
    assert trained["progress"]["runs"][0]["stop"]["reason"] == "target_met"
    assert trained["progress"]["target_success_rate"] == 80.0

    resp = httpx.post(f"{stack.url}/v1/jobs", json=easy, timeout=30)  # no budget: proposed
    assert resp.status_code == 202, resp.text
    sel = resp.json()["selection"]
    assert sel["warm_start"]["policy_id"] == trained["result"]["policy_id"]
    assert sel["budget"]["source"] in ("case", "size") and sel["budget"]["why"]
    recalled = finished(stack, resp.json()["id"])
    assert recalled["result"]["restarts"][0]["stop"] == {
        "reason": "recalled",
        "env_steps": 0,
        "target": 80.0,
    }
    assert recalled["progress"]["runs"][0]["env_steps"] == 0
    assert recalled["progress"]["runs"][0]["updates"] == 0
    assert recalled["result"]["recall"]["policy_id"] == trained["result"]["policy_id"]
    case_id = recalled["result"]["case"]["id"]
    assert case_id == trained["result"]["case"]["id"]
    results = httpx.get(f"{stack.url}/v1/cases/{case_id}/results", timeout=10).json()
    filed = next(r for r in results["items"] if r["job_id"] == recalled["id"])
    assert filed["provenance"]["recall"]["policy_id"] == trained["result"]["policy_id"]
    start = weights(stack, trained["result"]["policy_id"])
    kept = weights(stack, recalled["result"]["policy_id"])
    assert all(torch.equal(start[k], kept[k]) for k in start)
