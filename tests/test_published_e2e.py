"""Weights stay with their owner, through real API and worker processes on PostgreSQL and Redis
with keys on. A run that makes no update (learning_starts above its budget) ends with
its starting policy's weights, so whatever a job starts from, its owner can download: bob's jobs
must never start from alice's unpublished policy, by name or by `auto`, and may once an admin
publishes it. The weights are compared through /act's values on fixed observations, which hold
whatever the policy file's format."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from app.auth import keys
from tests.conftest import TINY_HP, Stack, new_stack, wait_for
from tests.test_act import pz_body
from worker.cli import cli

pytestmark = pytest.mark.e2e

# No update within the budget and the last weights kept: the job's policy is its start, to the bit.
FROZEN = {**TINY_HP, "learning_starts": 50_000, "keep_best": False}
COMMON: dict[str, Any] = {"algorithm": "crl_cbam", "restarts": 1, "eval_episodes": 3}
SEVEN: dict[str, Any] = {
    **COMMON,
    "task": {"kind": "formation", "n_agents": 7, "n_landmarks": 1},
    "hyperparameters": FROZEN,
    "budget": {"env_steps": 200},
    "seed": 7,  # not alice's: bob's random start can never be her weights by a shared seed
}


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, dict[str, Any]]]:
    """Its own database (an empty library) and three keys: alice and bob submit, one admin."""
    with new_stack(
        tmp_path_factory.mktemp("published"),
        COGRL_AUTH="keys",
        COGRL_RATE_LIMIT_PER_MINUTE="100000",
    ) as s:
        engine = create_engine(s.env["DATABASE_URL"])
        with Session(engine) as session, session.begin():
            who = {
                name: {
                    "Authorization": f"Bearer {keys.create_key(session, scope=scope, name=name).key}"
                }
                for name, scope in (("alice", "submit"), ("bob", "submit"), ("admin", "admin"))
            }
        engine.dispose()
        s.start_api()
        s.start_worker()
        yield s, who


def submit(s: Stack, auth: dict[str, str], body: dict[str, Any]) -> httpx.Response:
    return httpx.post(f"{s.url}/v1/jobs", json=body, headers=auth, timeout=30)


def finished(s: Stack, auth: dict[str, str], job_id: str) -> dict[str, Any]:
    def done() -> dict[str, Any] | None:
        j = httpx.get(f"{s.url}/v1/jobs/{job_id}", headers=auth, timeout=10).json()
        return j if j["status"] in ("succeeded", "failed", "cancelled") else None

    job = wait_for(done, 240, 0.5, f"job {job_id} to finish")
    assert job["status"] == "succeeded", (job["error"], s.log("worker")[-3000:])
    return job


def values(s: Stack, auth: dict[str, str], policy_id: str) -> np.ndarray:
    """The policy's Q-values on two fixed formation-5 observations (the agent axis is dynamic, so
    a seven-agent job's policy reads them too); 409 while the worker's export is not stored yet."""
    body, _ = pz_body(2, return_values=True)

    def answer() -> httpx.Response | None:
        r = httpx.post(f"{s.url}/v1/policies/{policy_id}/act", json=body, headers=auth, timeout=30)
        return None if r.status_code == 409 else r

    resp = wait_for(answer, 60, 0.5, f"policy {policy_id}'s ONNX file")
    assert resp.status_code == 200, resp.text
    return np.array(resp.json()["values"])


def test_no_key_starts_from_or_reads_another_keys_unpublished_weights(
    api: tuple[Stack, dict[str, Any]],
) -> None:
    s, who = api
    alice, bob, admin = who["alice"], who["bob"], who["admin"]
    first = submit(
        s,
        alice,
        {
            **COMMON,
            "preset": "formation-5",
            "hyperparameters": {**TINY_HP, "learning_starts": 100},
            "budget": {"env_steps": 600},
            "warm_start": "never",
        },
    )
    assert first.status_code == 202, first.text
    source = finished(s, alice, first.json()["id"])["result"]["policy_id"]
    theirs = values(s, alice, source)
    base = f"{s.url}/v1/policies/{source}"

    # Not readable: as absent as a policy that does not exist.
    body, _ = pz_body(1)
    assert httpx.get(base, headers=bob, timeout=10).status_code == 404
    assert httpx.get(f"{base}/checkpoint", headers=bob, timeout=10).status_code == 404
    assert httpx.get(f"{base}/export", headers=bob, timeout=10).status_code == 404
    assert httpx.post(f"{base}/act", json=body, headers=bob, timeout=10).status_code == 404
    # Not named: refused in the words of a policy that does not exist.
    named = submit(s, bob, {**SEVEN, "warm_start": {"policy": source}})
    missing = submit(s, bob, {**SEVEN, "warm_start": {"policy": "f" * 32}})
    assert named.status_code == missing.status_code == 422, named.text
    assert named.json()["errors"][0]["loc"] == ["body", "warm_start", "policy"]
    assert named.json()["errors"][0]["msg"].replace(source, "ID") == missing.json()["errors"][0][
        "msg"
    ].replace("f" * 32, "ID")
    # Not chosen by auto, though alice's case is the only neighbour: bob's frozen job trains from
    # random weights, and what he can download is not alice's.
    resp = submit(s, bob, SEVEN)
    assert resp.status_code == 202, resp.text
    sel = resp.json()["selection"]
    assert sel["warm_start"] is None and sel["warm_start_mode"] == "auto"
    assert "passed over case(s)" in sel["why"]["warm_start"], sel["why"]
    cold = finished(s, bob, resp.json()["id"])
    mine = cold["result"]["policy_id"]
    assert (
        httpx.get(f"{s.url}/v1/policies/{mine}/checkpoint", headers=bob, timeout=30).content
        != httpx.get(f"{base}/checkpoint", headers=alice, timeout=30).content
    )
    assert np.abs(values(s, bob, mine) - theirs).max() > 1e-3

    # Published by the admin: bob may read it, `auto` may choose it, and a job named from it
    # ends with its weights (the comparison above would have seen a copy).
    assert httpx.post(f"{base}/publish", headers=bob, timeout=10).status_code == 403
    resp = httpx.post(f"{base}/publish", headers=admin, timeout=10)
    assert resp.status_code == 200 and resp.json()["published"] is True, resp.text
    assert httpx.get(base, headers=bob, timeout=10).json()["published"] is True
    rec = httpx.post(
        f"{s.url}/v1/recommendations",
        json={**COMMON, "preset": "formation-5", "hyperparameters": FROZEN},
        headers=bob,
        timeout=30,
    )
    assert rec.status_code == 200 and rec.json()["warm_start"]["policy_id"] == source, rec.text
    resp = submit(s, bob, {**SEVEN, "warm_start": {"policy": source}})
    assert resp.status_code == 202, resp.text
    copied = finished(s, bob, resp.json()["id"])["result"]["policy_id"]
    assert np.abs(values(s, bob, copied) - theirs).max() < 1e-5

    # Withdrawn (by the CLI): no new start, no read; the copy made meanwhile stays bob's.
    secret = admin["Authorization"].removeprefix("Bearer ")
    out = CliRunner().invoke(
        cli, ["publish", source, "--withdraw", "--api", s.url, "--key", secret]
    )
    assert out.exit_code == 0 and "private to its owner" in out.output, out.output
    assert httpx.get(base, headers=bob, timeout=10).status_code == 404
    assert submit(s, bob, {**SEVEN, "warm_start": {"policy": source}}).status_code == 422
    assert httpx.get(f"{s.url}/v1/policies/{copied}", headers=bob, timeout=10).status_code == 200
