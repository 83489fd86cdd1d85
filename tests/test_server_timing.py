"""Server-Timing: every API response says where its time went (the SQL it ran, the matcher's steps,
the total), in the W3C header browsers show and the latency bench reads; off in production."""

from __future__ import annotations

from typing import Any

from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from app.timing import header, parse


def test_a_recommendation_reports_its_sql_and_the_matchers_steps(lib: Any, client: Any) -> None:
    r = client.post("/v1/recommendations", json={"preset": "formation-5"})
    assert r.status_code == 200, r.text
    value = r.headers["server-timing"]
    phases = parse(value)
    # the spec is stored, the library's state read, the matrix brought forward and queried
    assert {"db", "spec", "library", "match", "total"} <= set(phases)
    assert 'desc="' in value and "queries" in value.split("db;", 1)[1].split(",", 1)[0]
    assert all(ms >= 0 for ms in phases.values())
    # every step is inside the request, and the SQL inside the steps that ran it
    assert max(v for k, v in phases.items() if k != "total") <= phases["total"]
    again = parse(
        client.post("/v1/recommendations", json={"preset": "formation-5"}).headers["server-timing"]
    )
    assert "refresh" not in again  # the library did not change: the matrix is reused as it is


def test_every_route_has_it_and_production_leaves_it_out(client: Any) -> None:
    assert "total" in parse(client.get("/healthz").headers["server-timing"])
    assert Settings(profile="development").server_timing is True
    prod = {
        "secret_key": "x" * 40,
        "auth": "keys",
        "database_url": "postgresql://h/db",
        "broker_url": "redis://h",
    }
    assert Settings(profile="production", **prod).server_timing is False
    assert Settings(profile="production", server_timing=True, **prod).server_timing is True
    with TestClient(create_app(Settings(server_timing=False)), client=("127.0.0.1", 50000)) as c:
        assert "server-timing" not in c.get("/healthz").headers


def test_a_collection_inside_a_request_is_charged_to_it() -> None:
    import gc

    from app import timing

    timing.time_collections()
    phases: timing.Phases = {}
    token = timing._current.set(phases)
    try:
        gc.collect()
    finally:
        timing._current.reset(token)
    assert phases["gc2"][1] == 1 and phases["gc2"][0] >= 0
    gc.collect()  # outside a request: charged to none
    assert phases["gc2"][1] == 1


def test_the_header_round_trips() -> None:
    value = header({"db": [3.25, 4], "match": [0.5, 1]}, 12.0)
    assert value == 'db;dur=3.25;desc="4 queries", match;dur=0.50, total;dur=12.00'
    assert parse(value) == {"db": 3.25, "match": 0.5, "total": 12.0}
