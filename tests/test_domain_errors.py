"""The services raise domain errors (app.errors.CogrlError), never HTTP ones, and the app
translates them once: the same JSON as FastAPI's own errors for the API, an HTML page for the
dashboard. A source check keeps the HTTP layer out of the services."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from app.errors import Conflict, InvalidField, NotFound, from_pydantic
from app.http_errors import http_status
from tests.test_architecture import imports

ROOT = Path(__file__).resolve().parent.parent
# Every module of the domain packages but their routes: the services, schemas, queries and the
# ONNX runner, which a Celery task may call. (app/auth holds the FastAPI dependencies themselves.)
DOMAINS = ("scenarios", "jobs", "artifacts", "library", "policies", "self_learning")
SERVICES = sorted(
    str(p.relative_to(ROOT))
    for domain in DOMAINS
    for p in (ROOT / "app" / domain).glob("*.py")
    if p.name != "routes.py"
)


@pytest.mark.parametrize("module", SERVICES)
def test_services_import_no_http_layer(module: str) -> None:
    assert {"fastapi", "starlette"} & {top for _, top in imports(ROOT / module)} == set()


def test_each_domain_error_has_its_status() -> None:
    assert http_status(NotFound("job", "x")) == 404
    assert http_status(Conflict("taken")) == 409
    assert http_status(InvalidField(("restarts",), "too many")) == 422


def test_pydantic_errors_keep_their_type_under_the_prefix() -> None:
    from pydantic import BaseModel, ValidationError

    class M(BaseModel):
        lr: float

    with pytest.raises(ValidationError) as caught:
        M(lr="x")  # type: ignore[arg-type]
    err = from_pydantic(caught.value, ("hyperparameters",)).errors()
    assert err == [
        {
            "type": "float_parsing",
            "loc": ("hyperparameters", "lr"),
            "msg": "Input should be a valid number, unable to parse string as a number",
            "input": None,
        }
    ]


def test_a_service_refusal_answers_as_a_validation_error_does(client: Any) -> None:
    resp = client.post("/v1/jobs", json={"preset": "formation-5", "budget": {"env_steps": 10**12}})
    assert resp.status_code == 422
    body = resp.json()
    assert (
        body["errors"][0]["loc"] == ["body", "budget", "env_steps"]
        and body["errors"][0]["type"] == "value_error"
    )
    assert body["message"].startswith("budget.env_steps: must be at most")
    missing = client.get("/v1/jobs/" + "0" * 32)
    assert missing.status_code == 404 and missing.json() == {
        "type": "urn:cogrl:problem:not-found",
        "title": "No such object",
        "status": 404,
        "detail": f"job {'0' * 32} not found",
        "instance": f"/v1/jobs/{'0' * 32}",
        "message": f"job {'0' * 32} not found",
    }


def test_a_missing_job_is_the_dashboard_404_page(client: Any) -> None:
    resp = client.get("/jobs/" + "0" * 32)
    assert resp.status_code == 404 and "text/html" in resp.headers["content-type"]
    assert f"job {'0' * 32} not found" in resp.text


def test_services_locate_fields_in_their_input_and_the_edge_names_the_part() -> None:
    """A service names the field by its path in what it was given; the HTTP answer puts the
    request's part in front, so the services do not know they serve HTTP."""
    from app.http_errors import as_validation_error

    in_body = InvalidField(("budget", "env_steps"), "must be at most 10")
    assert in_body.errors()[0]["loc"] == ("budget", "env_steps")
    assert in_body.message == "budget.env_steps: must be at most 10"
    assert as_validation_error(in_body).errors()[0]["loc"] == ("body", "budget", "env_steps")
    in_query = InvalidField(("offset",), "at most 10", part="query")
    assert as_validation_error(in_query).errors()[0]["loc"] == ("query", "offset")
