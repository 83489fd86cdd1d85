"""Bad input: every refusal is a 4xx whose message names the field and the limit, never a 500."""

from __future__ import annotations

import json
from typing import Any

import pytest

GOOD: dict[str, Any] = {
    "task": {"kind": "formation", "n_agents": 5, "n_landmarks": 1},
    "environment": {"map_size": 3.0, "n_obstacles": 2, "seed": 0},
    "algorithm": "auto",
    "budget": {"env_steps": 20000},
    "restarts": 1,
}


def with_(path: str, value: Any) -> dict[str, Any]:
    body = json.loads(json.dumps(GOOD))
    *parents, leaf = path.split(".")
    node = body
    for p in parents:
        node = node[p]
    node[leaf] = value
    return body


CASES = [
    # (change, expected status, words the message must contain)
    (
        ("task", {"kind": "containment", "n_agents": 7, "n_landmarks": 2}),
        422,
        ["task.n_agents", "whole number", "7/2"],
    ),
    (("task.n_agents", 0), 422, ["task.n_agents", "greater than or equal to 1"]),
    (("task.n_agents", 201), 422, ["task.n_agents", "less than or equal to 200"]),
    (("environment.map_size", 0.5), 422, ["environment.map_size", "greater than or equal to 1"]),
    (("environment.map_size", 25), 422, ["environment.map_size", "less than or equal to 20"]),
    (("budget.env_steps", 10**9), 422, ["budget.env_steps", "at most"]),
    (("restarts", 100), 422, ["restarts", "at most"]),
    (("task.kind", "swarm"), 422, ["task.kind"]),
    (("task.colour", "red"), 422, ["task.colour", "Extra inputs are not permitted"]),
    (("algorithm", "nope"), 422, ["algorithm", "unknown algorithm"]),
    (("hyperparameters", {"lr": 5.0}), 422, ["hyperparameters.lr", "less than or equal to 0.01"]),
    (("hyperparameters", {"nope": 1}), 422, ["hyperparameters.nope"]),
    (("hyperparameters", {"extra_team": 201}), 422, ["hyperparameters.extra_team", "200"]),
    (("hyperparameters", {"extra_team": 400}), 422, ["hyperparameters.extra_team"]),
    (("task.n_landmarks", 2), 422, ["n_landmarks", "formation control has exactly 1 landmark"]),
    (("preset", "formation-99"), 422, ["preset"]),
]


@pytest.mark.parametrize(
    "change,code,words", CASES, ids=[c[0][0] + "=" + str(c[0][1]) for c in CASES]
)
def test_refusals_name_the_field_and_limit(client, change, code, words) -> None:
    resp = client.post("/v1/jobs", json=with_(*change))
    assert resp.status_code == code, resp.text
    message = resp.json()["message"]
    for w in words:
        assert w in message, (w, message)


def test_containment_needs_two_landmarks(client) -> None:
    body = with_("task", {"kind": "containment", "n_agents": 8, "n_landmarks": 1})
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 422
    assert "task.n_landmarks" in resp.json()["message"] and "at least 2" in resp.json()["message"]


def test_an_extra_team_that_does_not_fit_the_scenario_is_refused_by_name(client) -> None:
    body = with_("task", {"kind": "containment", "n_agents": 8, "n_landmarks": 2})
    body["environment"]["n_obstacles"] = 0
    body["hyperparameters"] = {"extra_team": 9}
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 422, resp.text
    message = resp.json()["message"]
    assert "hyperparameters.extra_team" in message and "9/2" in message, message
    body["hyperparameters"] = {"extra_team": 12}
    assert client.post("/v1/jobs", json=body).status_code in (200, 201, 202)


def test_crowded_map_refused(client) -> None:
    body = with_("task.n_agents", 200)
    body["environment"]["map_size"] = 3.0
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 422
    assert "task.n_agents" in resp.json()["message"] and "cover" in resp.json()["message"]


def test_layout_refusal_holds_when_asked_again(client) -> None:
    # Feasibility is kept per scenario (app.scenarios.service): a second ask gets the same refusal, and a
    # feasible scenario beside it is not refused.
    body = with_("task", {"kind": "containment", "n_agents": 10, "n_landmarks": 5})
    body["environment"] = {"map_size": 3.0, "n_obstacles": 0}
    for _ in range(2):
        resp = client.post("/v1/recommendations", json=body)
        assert resp.status_code == 422, resp.text
        assert "task.n_landmarks" in resp.json()["message"]
        assert "do not fit" in resp.json()["message"]
    assert client.post("/v1/recommendations", json=GOOD).status_code == 200


def test_the_api_process_freezes_what_it_imported(client) -> None:
    # A full collection then walks only what requests create (docs/benchmarks.md: an 88 ms
    # stall at 100,000 cases before).
    import gc

    assert gc.get_freeze_count() > 10_000


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinity_refused(client, token) -> None:
    raw = json.dumps(GOOD).replace('"map_size": 3.0', f'"map_size": {token}')
    resp = client.post("/v1/jobs", content=raw, headers={"content-type": "application/json"})
    assert resp.status_code == 422
    assert "environment.map_size" in resp.json()["message"]


def test_body_too_large_is_413(client) -> None:
    body = with_("hyperparameters", {"x" * 100_000: 1})
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 413
    assert "bytes" in resp.json()["detail"]


def test_body_without_length_is_capped_too(client) -> None:
    def chunks():
        yield b'{"task": {"kind": "formation", "n_agents": 5}, "pad": "'
        for _ in range(200):
            yield b"x" * 1000
        yield b'"}'

    resp = client.post("/v1/jobs", content=chunks(), headers={"content-type": "application/json"})
    assert resp.status_code == 413


def test_malformed_json_is_422(client) -> None:
    resp = client.post(
        "/v1/jobs", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert resp.status_code == 422


def test_missing_task_without_preset(client) -> None:
    resp = client.post("/v1/jobs", json={"budget": {"env_steps": 1000}})
    assert resp.status_code == 422
    assert "preset" in resp.json()["message"] and "task" in resp.json()["message"]


def test_unknown_job_is_404(client) -> None:
    assert client.get("/v1/jobs/" + "0" * 32).status_code == 404
    assert client.post("/v1/jobs/" + "0" * 32 + "/cancel").status_code == 404
    assert client.get("/v1/policies/" + "0" * 32 + "/checkpoint").status_code == 404


def test_paging_bounds(client) -> None:
    assert client.get("/v1/jobs", params={"limit": 0}).status_code == 422
    assert client.get("/v1/jobs", params={"limit": 1000}).status_code == 422
    assert client.get("/v1/jobs", params={"status": "weird"}).status_code == 422
