"""GET /metrics, read as Prometheus reads it (prometheus_client's own parser): request counts by
route template, and the deployment's figures read from the real PostgreSQL test transaction and
the real Redis queue at scrape time; the admin scope with keys."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import update

from app import queue
from app.artifacts.service import ArtifactKind, save_artifact
from app.auth import keys
from app.db import db_ago
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.models import Job, Run, RunStatus
from app.settings import get_settings

Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


def scrape(client: TestClient, **headers: str) -> Samples:
    resp = client.get("/metrics", headers=headers)
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"].startswith("text/plain; version=0.0.4")
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(resp.text)
        for s in family.samples
    }


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples.get((name, frozenset(labels.items())), 0.0)


def series(samples: Samples, name: str) -> list[dict[str, str]]:
    return [dict(labels) for n, labels in samples if n == name]


def test_requests_are_counted_by_route_template_method_and_status(client: TestClient) -> None:
    job = "0" * 32
    assert client.get("/v1/presets").status_code == 200
    assert client.get("/v1/presets").status_code == 200
    assert client.get(f"/v1/jobs/{job}").status_code == 404
    assert client.get("/v1/jobs/" + "f" * 32).status_code == 404
    assert client.get("/v1/jobs?limit=0").status_code == 422
    assert client.get("/no/such/path").status_code == 404
    assert client.get("/another/one").status_code == 404
    # Refused by the body limit before the router: still labelled by the route it was for.
    assert client.post("/v1/jobs", content=b"x" * (70 * 1024)).status_code == 413
    # A method no label names: one value for all of them.
    assert client.request("BREW", "/v1/presets").status_code == 405
    got = scrape(client)

    requests = "cogrl_http_requests_total"
    assert value(got, requests, method="GET", route="/v1/presets", status="200") == 2
    assert value(got, requests, method="GET", route="/v1/jobs/{job_id}", status="404") == 2
    assert value(got, requests, method="GET", route="/v1/jobs", status="422") == 1
    assert value(got, requests, method="GET", route="unmatched", status="404") == 2
    assert value(got, requests, method="POST", route="/v1/jobs", status="413") == 1
    assert value(got, requests, method="other", route="/v1/presets", status="405") == 1
    routes = {labels["route"] for labels in series(got, requests)}
    assert not any(job in r or "f" * 32 in r or "no/such" in r for r in routes), routes

    hist = "cogrl_http_request_duration_seconds"
    assert value(got, f"{hist}_count", method="GET", route="/v1/jobs/{job_id}") == 2
    assert value(got, f"{hist}_bucket", method="GET", route="unmatched", le="+Inf") == 2
    assert value(got, f"{hist}_sum", method="GET", route="/v1/presets") > 0
    # The scrape counts itself for the next one; process figures come with it.
    again = scrape(client)
    assert value(again, requests, method="GET", route="/metrics", status="200") == 1
    assert ("process_resident_memory_bytes", frozenset()) in again
    assert "/metrics" not in client.app.openapi()["paths"]  # type: ignore[attr-defined]


@pytest.fixture
def state(client: TestClient, db: Any) -> Iterator[tuple[Samples, Samples]]:
    """The figures before and after the test adds two jobs and a few artifacts.

    Job A (3 restarts): one run running on worker a (its last beat 30 s ago by the database's
    clock), one failed on worker b after 42 s of wall time, one queued. Job B (1 restart): queued.
    """
    before = scrape(client)
    a = jobs.create_job(db, JobIn(preset="formation-5", restarts=3).submission())
    jobs.create_job(db, JobIn(preset="formation-5", restarts=1).submission())
    running, failed, _ = a.runs
    assert job_runs.claim_run(db, running.id, "metrics-a:1:aa") is not None
    assert job_runs.claim_run(db, failed.id, "metrics-b:2:bb") is not None
    db.execute(update(Run).where(Run.id == running.id).values(heartbeat_at=db_ago(30)))
    job_runs.finish_run(
        db, failed, RunStatus.FAILED, wall_s=42.0, error="test", worker="metrics-b:2:bb"
    )
    for kind, size in ((ArtifactKind.EPISODE, 1234), (ArtifactKind.EPISODE, 766)):
        save_artifact(
            db,
            kind=kind,
            content=b"e" * size,
            filename="episode.npz",
            media_type="application/octet-stream",
            job_id=a.id,
            run_id=running.id,
        )
    save_artifact(
        db,
        kind=ArtifactKind.CHECKPOINT,
        content=b"c" * 100,
        filename="ckpt",
        media_type="application/octet-stream",
        job_id=a.id,
        run_id=running.id,
    )
    db.flush()
    yield before, scrape(client)


def delta(state: tuple[Samples, Samples], name: str, **labels: str) -> float:
    before, after = state
    return value(after, name, **labels) - value(before, name, **labels)


def test_jobs_and_runs_by_state_are_the_rows(state: tuple[Samples, Samples]) -> None:
    jobs_by = {s: delta(state, "cogrl_jobs", status=s) for s in ("queued", "running", "failed")}
    assert jobs_by == {"queued": 1, "running": 1, "failed": 0}
    runs_by = {
        s: delta(state, "cogrl_runs", status=s)
        for s in ("queued", "running", "failed", "succeeded")
    }
    assert runs_by == {"queued": 2, "running": 1, "failed": 1, "succeeded": 0}
    # Every state is there, with 0 where no row has it.
    after = state[1]
    assert {labels["status"] for labels in series(after, "cogrl_jobs")} == {
        "queued",
        "running",
        "succeeded",
        "failed",
        "cancelled",
    }


def test_run_wall_time_heartbeats_and_artifact_bytes(state: tuple[Samples, Samples]) -> None:
    wall = "cogrl_run_wall_seconds"
    assert delta(state, f"{wall}_bucket", status="failed", le="30.0") == 0
    assert delta(state, f"{wall}_bucket", status="failed", le="60.0") == 1
    assert delta(state, f"{wall}_bucket", status="failed", le="+Inf") == 1
    assert delta(state, f"{wall}_gcount", status="failed") == 1
    assert delta(state, f"{wall}_gsum", status="failed") == pytest.approx(42.0)

    after = state[1]
    age = value(after, "cogrl_worker_heartbeat_age_seconds", worker="metrics-a:1:aa")
    assert 30 <= age < 90, age
    # Only running runs have a heartbeat that matters: worker b's run is over.
    workers = {w["worker"] for w in series(after, "cogrl_worker_heartbeat_age_seconds")}
    assert "metrics-a:1:aa" in workers and "metrics-b:2:bb" not in workers

    assert delta(state, "cogrl_artifact_bytes", kind="episode") == 2000
    assert delta(state, "cogrl_artifacts", kind="episode") == 2
    assert delta(state, "cogrl_artifact_bytes", kind="checkpoint") == 100
    assert delta(state, "cogrl_artifact_bytes", kind="policy") == 0
    assert {k["kind"] for k in series(after, "cogrl_artifact_bytes")} == {
        k.value for k in ArtifactKind
    }
    assert value(after, "cogrl_metrics_source_up", source="database") == 1


def test_queue_depth_is_the_redis_queue(client: TestClient, db: Any) -> None:
    """A submitted job's restarts go to the real Redis queue, which no worker of this test
    session consumes; the scrape reads them there."""
    name = get_settings().queue
    before = value(scrape(client), "cogrl_queue_messages", queue=name)
    resp = client.post(
        "/v1/jobs", json={"preset": "formation-5", "budget": {"env_steps": 1000}, "restarts": 2}
    )
    assert resp.status_code == 202, resp.text
    job = db.get(Job, resp.json()["id"])
    run_ids = {r.id for r in job.runs}
    held = queue.held_runs()
    assert held is not None and run_ids <= held.ready  # the messages are in Redis
    after = scrape(client)
    assert value(after, "cogrl_queue_messages", queue=name) - before == 2
    for other in (f"{name}-housekeeping", f"{name}-gpu"):  # every queue is scraped, gpu's too
        assert ("cogrl_queue_messages", frozenset({("queue", other)})) in after
    assert value(after, "cogrl_metrics_source_up", source="broker") == 1


def test_with_keys_metrics_needs_the_admin_scope(keyed: TestClient, db: Any) -> None:
    def bearer(scope: str) -> str:
        return "Bearer " + keys.create_key(db, scope=scope, name=f"metrics {scope}").key

    assert keyed.get("/metrics").status_code == 401
    for scope in ("read", "submit"):
        resp = keyed.get("/metrics", headers={"Authorization": bearer(scope)})
        assert resp.status_code == 403 and "admin" in resp.json()["detail"], resp.text
    admin = bearer("admin")
    # Prometheus scrapes every 15 s with one key; a few in a row are all answered.
    for _ in range(5):
        got = scrape(keyed, Authorization=admin)
    assert (
        value(got, "cogrl_http_requests_total", method="GET", route="/metrics", status="403") == 2
    )
    assert (
        value(got, "cogrl_http_requests_total", method="GET", route="/metrics", status="401") == 1
    )
