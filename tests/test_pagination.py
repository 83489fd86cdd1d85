"""Listings are bounded: an offset past 10,000 is a 422 naming it, a count stops at 10,000 rows, and
a cursor (keyset) goes on to any depth; a case's results come a page at a time, on the API and on
its page. On real PostgreSQL, the app in process on the test's rolled-back transaction."""

from __future__ import annotations

import base64
import json
from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import insert, update

from app.db import utcnow
from app.jobs import service as jobs
from app.models import Case, CaseResult, Job, new_id
from app.pagination import MAX_OFFSET, MAX_TOTAL
from app.scenarios import service as specs
from cogrl.client import Client
from learn import registry
from tests.conftest import user_selection
from tests.test_cognition import FORMATION, file

LISTINGS = ["/v1/jobs", "/v1/cases", "/v1/self-learning/runs", "/v1/cases/{case}/results"]


@pytest.fixture
def case_id(lib: Any) -> str:
    return file(lib, FORMATION, mean=0.5).case_id


def add_jobs(db: Any, n: int) -> list[str]:
    """n jobs, three of them sharing one creation time: the id breaks the tie."""
    row = specs.store(db, FORMATION)
    hp = registry.parse("crl_cbam", {}).model_dump()
    made = [
        jobs.insert_job(
            db,
            spec_row=row,
            selection=user_selection(FORMATION, hp),
            budget_env_steps=1000,
            restarts=1,
            seed=i,
            eval_episodes=3,
            purpose="online",
        )
        for i in range(n)
    ]
    db.flush()
    base = utcnow() + timedelta(days=1)  # newer than every other job in the database
    for i, j in enumerate(made):
        j.created_at = base if i < 3 else base - timedelta(seconds=i)
    db.flush()
    return [j.id for j in made]


def walk(client: TestClient, path: str, limit: int, **params: Any) -> Iterator[dict[str, Any]]:
    cursor = None
    while True:
        given = {"limit": limit, "cursor": cursor, **params}
        page = client.get(path, params={k: v for k, v in given.items() if v is not None})
        assert page.status_code == 200, page.text
        body = page.json()
        yield body
        cursor = body["next"]
        if cursor is None:
            return


def test_an_offset_past_the_bound_is_a_422_naming_it_and_its_limit(
    client: TestClient, case_id: str
) -> None:
    for path in LISTINGS:
        url = path.format(case=case_id)
        at = client.get(url, params={"offset": MAX_OFFSET})
        assert at.status_code == 200 and at.json()["items"] == [], (url, at.text)
        past = client.get(url, params={"offset": MAX_OFFSET + 1})
        assert past.status_code == 422, (url, past.text)
        assert "offset" in past.json()["message"] and "10000" in past.json()["message"]
        assert client.get(url, params={"offset": 10_000_000}).status_code == 422


def test_a_cursor_walks_every_job_once_in_order_as_offsets_do(client: TestClient, db: Any) -> None:
    ids = add_jobs(db, 8)
    # Newest first; ties on the timestamp in descending id, as the listing orders them.
    expected = sorted(ids[:3], reverse=True) + ids[3:]
    pages = list(walk(client, "/v1/jobs", 3))
    seen = [j["id"] for p in pages for j in p["items"]]
    assert seen[:8] == expected and len(seen) == len(set(seen))
    assert pages[0]["total"] == pages[-1]["total"] == len(seen) and pages[0]["total_exact"]
    by_offset = [
        j["id"]
        for off in range(0, len(seen), 3)
        for j in client.get("/v1/jobs", params={"limit": 3, "offset": off}).json()["items"]
    ]
    assert by_offset == seen
    # A cursor and an offset together: the offset counts from the cursor.
    after = client.get("/v1/jobs", params={"limit": 2, "cursor": pages[0]["next"], "offset": 1})
    assert [j["id"] for j in after.json()["items"]] == seen[4:6]
    # Filters hold across pages.
    db.execute(update(Job).where(Job.id.in_(ids[:2])).values(status="cancelled"))
    db.flush()
    cancelled = [
        j["id"] for p in walk(client, "/v1/jobs", 1, status="cancelled") for j in p["items"]
    ]
    assert set(ids[:2]) <= set(cancelled)


def cursor(raw: bytes) -> str:
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


@pytest.mark.parametrize(
    "bad",
    [
        "!!!",
        "x",
        cursor(b"not json"),
        cursor(b"[1, 2, 3]"),
        cursor(json.dumps(["2026-01-01T00:00:00+00:00", "a\x00b"]).encode()),
        cursor(json.dumps(["2026-01-01T00:00:00", "ab"]).encode()),  # no timezone
        cursor(json.dumps(["yesterday", "ab"]).encode()),
        cursor(json.dumps(["2026-01-01T00:00:00+00:00", 7]).encode()),
        cursor(json.dumps({"a": 1}).encode()),
        cursor("²".encode()),
    ],
)
def test_a_cursor_we_never_gave_is_a_422_naming_it(
    client: TestClient, case_id: str, bad: str
) -> None:
    for path in LISTINGS:
        resp = client.get(path.format(case=case_id), params={"cursor": bad})
        assert resp.status_code == 422, (path, bad, resp.text)
        assert "cursor" in resp.json()["message"]
    assert client.get("/v1/jobs", params={"cursor": "a" * 201}).status_code == 422


def add_results(db: Any, case_id: str, n: int) -> None:
    """n more results for a case in one statement, each a second older than the one before."""
    now = utcnow()
    db.execute(
        insert(CaseResult),
        [
            {
                "id": new_id(),
                "case_id": case_id,
                "job_id": None,
                "algorithm": "crl_cbam",
                "hyperparameters": {},
                "score": 0.5,
                "score_std": 0.0,
                "restarts": 1,
                "budget_env_steps": 1000,
                "metrics": {},
                "outcome": "kept_incumbent",
                "reason": f"result {i}",
                "provenance": {},
                "created_at": now - timedelta(seconds=i + 1),
            }
            for i in range(n)
        ],
    )
    db.flush()


def test_a_long_history_is_paged_and_counted_up_to_the_bound(
    client: TestClient, lib: Any, case_id: str
) -> None:
    add_results(lib, case_id, MAX_TOTAL + 50)
    url = f"/v1/cases/{case_id}/results"
    first = client.get(url).json()
    assert len(first["items"]) == 100 and first["items"][0]["outcome"] == "kept_incumbent"
    assert first["total"] == MAX_TOTAL and first["total_exact"] is False
    newest = client.get(url, params={"order": "newest", "limit": 2}).json()["items"]
    assert newest[0]["outcome"] == "first"  # filed just now, after every inserted one
    # Past the offset bound by cursor: the last page from offset 10,000 goes on to the end.
    deep = client.get(url, params={"offset": MAX_OFFSET, "limit": 200}).json()
    assert len(deep["items"]) == 51 and deep["next"] is None
    start = client.get(url, params={"offset": MAX_OFFSET - 1, "limit": 1}).json()
    rest = [r for p in walk(client, url, 200) for r in p["items"]]
    assert len(rest) == MAX_TOTAL + 51 and len({r["id"] for r in rest}) == len(rest)
    assert rest[MAX_OFFSET - 1]["id"] == start["items"][0]["id"]
    # The case page shows the newest 50 and links to the older ones, never the whole history.
    html = client.get(f"/cases/{case_id}").text
    assert html.count('<tr id="result-') == 50 and "10,000+" in html
    assert "results_page=2" in html and "older results" in html
    second = client.get(f"/cases/{case_id}", params={"results_page": 2}).text
    assert "result 48" in html and "result 49" not in html
    assert "result 49" in second and "result 48" not in second
    beyond = client.get(f"/cases/{case_id}", params={"results_page": MAX_OFFSET // 50 + 2})
    assert beyond.status_code == 422 and "results_page" in beyond.text


def test_the_client_follows_cursors(client: TestClient, db: Any, lib: Any) -> None:
    ids = add_jobs(db, 5)
    case_id = file(lib, FORMATION, mean=0.5).case_id
    add_results(lib, case_id, 250)
    api = Client("http://testserver", transport=client._transport, max_retries=1, backoff_s=0.0)
    every = [j["id"] for j in api.iter_jobs(page_size=2)]
    assert every[:5] == sorted(ids[:3], reverse=True) + ids[3:] and len(every) == len(set(every))
    results = api.case_results(case_id)
    assert len(results) == 251 and results[-1]["outcome"] == "first"  # oldest first, whole
    assert lib.get(Case, case_id) is not None
