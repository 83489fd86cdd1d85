"""Every error the API answers is an RFC 9457 problem (application/problem+json): each class of
error, through the real app on the PostgreSQL test transaction, and the schema that says so."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.exc import OperationalError

from app.auth import keys
from app.http_errors import PROBLEM_MEDIA_TYPE
from app.settings import get_settings
from tests.conftest import keyed_app

BODY: dict[str, Any] = {"preset": "formation-5", "budget": {"env_steps": 1000}}
MEMBERS = {"type", "title", "status", "detail", "instance", "message"}


def problem(resp: Any, status: int, kind: str | None = None) -> dict[str, Any]:
    """The answer's problem, checked against RFC 9457's members and ours."""
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"] == PROBLEM_MEDIA_TYPE, resp.headers
    body = resp.json()
    assert MEMBERS <= set(body), body
    assert body["status"] == status and body["detail"] == body["message"] and body["title"]
    assert body["instance"] == resp.request.url.path
    assert body["type"] == (f"urn:cogrl:problem:{kind}" if kind else "about:blank"), body
    return body


def bearer(db: Any, scope: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {keys.create_key(db, scope=scope, name=scope).key}"}


def test_validation_errors_name_each_field(client: TestClient) -> None:
    """The request models' own refusals (FastAPI's) and a service's (the cap is a setting)."""
    bad = client.post("/v1/jobs", json={"preset": "formation-5", "restarts": 0, "seed": -1})
    body = problem(bad, 422, "invalid")
    assert {e["field"] for e in body["errors"]} == {"restarts", "seed"}
    assert all({"loc", "field", "msg", "type"} <= set(e) for e in body["errors"])
    assert body["detail"].startswith("restarts: ") or body["detail"].startswith("seed: ")
    capped = client.post("/v1/jobs", json={**BODY, "budget": {"env_steps": 10**12}})
    body = problem(capped, 422, "invalid")
    assert body["errors"][0]["loc"] == ["body", "budget", "env_steps"]
    assert "COGRL_MAX_ENV_STEPS" in body["detail"]
    query = problem(client.get("/v1/jobs", params={"limit": 0}), 422, "invalid")
    assert query["errors"][0]["loc"][0] == "query"


def test_not_found_conflict_and_unknown_paths(client: TestClient, db: Any) -> None:
    problem(client.get("/v1/jobs/" + "0" * 32), 404, "not-found")
    problem(client.get("/v1/no-such-route"), 404)  # Starlette's own: about:blank
    problem(client.put("/v1/jobs"), 405)
    assert client.put("/v1/jobs").headers["allow"] == "GET, HEAD, POST"
    first = client.post("/v1/jobs", json=BODY, headers={"Idempotency-Key": "k-1"})
    assert first.status_code == 202, first.text
    reused = client.post("/v1/jobs", json={**BODY, "seed": 3}, headers={"Idempotency-Key": "k-1"})
    assert "another body" in problem(reused, 409, "conflict")["detail"]


def test_bodies_the_middleware_refuses(client: TestClient) -> None:
    limit = get_settings().max_body_bytes
    big = client.post(
        "/v1/jobs", content=b"{" + b" " * limit + b"}", headers={"content-type": "application/json"}
    )
    assert "COGRL_MAX_BODY_BYTES" in problem(big, 413)["detail"]
    broken = client.post(
        "/v1/jobs", content=b"{not json", headers={"content-type": "application/json"}
    )
    problem(broken, 422, "invalid")
    # Bodies are parsed by orjson (app/routing.py); where it is stricter than json.loads (a NaN
    # literal, an integer past 64 bits) the value still reaches validation, which names it.
    for text in (
        b'{"preset": "formation-5", "restarts": NaN}',
        b'{"preset": "formation-5", "restarts": 123456789012345678901234567890}',
    ):
        bad = client.post("/v1/jobs", content=text, headers={"content-type": "application/json"})
        errors = problem(bad, 422, "invalid")["errors"]
        assert [e["loc"] for e in errors] == [["body", "restarts"]], errors


def test_keys_scopes_rate_limits_and_quotas(monkeypatch: pytest.MonkeyPatch, db: Any) -> None:
    with keyed_app(
        monkeypatch,
        db,
        COGRL_RATE_LIMIT_PER_MINUTE="2",
        COGRL_RATE_LIMIT_URL="memory://",
        COGRL_QUOTA_JOBS_PER_DAY="1",
    ) as api:
        problem(api.get("/v1/jobs"), 401)
        assert api.get("/v1/jobs").headers.get("www-authenticate", "").startswith("Bearer")
        reader, submitter = bearer(db, "read"), bearer(db, "submit")
        assert "scope" in problem(api.post("/v1/jobs", json=BODY, headers=reader), 403)["detail"]
        assert api.post("/v1/jobs", json=BODY, headers=submitter).status_code == 202
        over = api.post("/v1/jobs", json=BODY, headers=submitter)
        body = problem(over, 429, "quota-exceeded")
        assert "COGRL_QUOTA_JOBS_PER_DAY" in body["detail"] and over.headers["x-cogrl-quota"]
        limited = api.get("/v1/presets", headers=reader)
        limited = api.get("/v1/presets", headers=reader)
        body = problem(limited, 429)
        assert "2 requests a minute" in body["detail"] and limited.headers["retry-after"]


def test_the_database_away_and_a_bug(client: TestClient) -> None:
    app = client.app

    def database_away() -> None:
        raise OperationalError("SELECT 1", {}, Exception("connection refused"))

    def bug() -> None:
        raise RuntimeError("a secret that must not leak")

    app.add_api_route("/v1/test-database-away", database_away)  # type: ignore[attr-defined]
    app.add_api_route("/v1/test-bug", bug)  # type: ignore[attr-defined]
    away = client.get("/v1/test-database-away")
    problem(away, 503, "database-unavailable")
    assert away.headers["retry-after"] == "2"
    with TestClient(app, raise_server_exceptions=False, client=("127.0.0.1", 50000)) as c:
        crashed = c.get("/v1/test-bug")
    assert "secret" not in crashed.text
    problem(crashed, 500, "internal")


def test_the_schema_declares_problems_on_every_error_response(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    components = schema["components"]["schemas"]
    assert "HTTPValidationError" not in components and {"Problem", "ValidationProblem"} <= set(
        components
    )
    seen = 0
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            for code, response in op["responses"].items():
                if code[0] in "45" and "content" in response:
                    assert set(response["content"]) == {PROBLEM_MEDIA_TYPE}, (path, method, code)
                    ref = response["content"][PROBLEM_MEDIA_TYPE]["schema"]["$ref"]
                    assert ref.rsplit("/", 1)[1] in ("Problem", "ValidationProblem"), ref
                    seen += 1
    assert seen > 100, seen


def test_the_client_reads_the_problem(client: TestClient) -> None:
    from cogrl.client import NotFound, ValidationError, error_from

    refused = error_from(client.post("/v1/jobs", json={"preset": "formation-5", "restarts": 0}))
    assert isinstance(refused, ValidationError) and refused.fields == ["restarts"]
    assert refused.type == "urn:cogrl:problem:invalid" and refused.message.startswith("restarts:")
    missing = error_from(client.get("/v1/jobs/" + "0" * 32))
    assert isinstance(missing, NotFound) and missing.detail == f"job {'0' * 32} not found"
    assert missing.problem is not None and missing.problem["instance"] == f"/v1/jobs/{'0' * 32}"
