"""Compute is a resource: per-key quotas (429) and the wall-time check at submit (422).

The API in process with COGRL_AUTH=keys on the test's PostgreSQL transaction; the broker is not
needed (runs stay queued, which is what the quotas count). The job path itself, a time limit
hit by a real worker and bad input that is not retried, is in tests/test_run_limits_e2e.py.
"""

from __future__ import annotations

from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, update

from app.auth import keys
from app.db import utcnow
from app.library import budgets
from app.models import Job, Run
from app.settings import get_settings
from sim.spec import preset
from tests.conftest import keyed_app

BODY: dict[str, Any] = {"preset": "formation-5", "budget": {"env_steps": 1000}}


@pytest.fixture
def api(monkeypatch: pytest.MonkeyPatch, db: Any) -> Iterator[TestClient]:
    with keyed_app(monkeypatch, db, COGRL_RATE_LIMIT_PER_MINUTE="0") as c:
        yield c


def quota(monkeypatch: pytest.MonkeyPatch, **values: int) -> None:
    for name, value in values.items():
        monkeypatch.setenv(f"COGRL_QUOTA_{name.upper()}", str(value))
    get_settings.cache_clear()


def bearer(db: Any, name: str, scope: str = "submit") -> dict[str, str]:
    return {"Authorization": f"Bearer {keys.create_key(db, scope=scope, name=name).key}"}


def jobs_of(db: Any, headers: dict[str, str]) -> int:
    key_id = keys.key_id_of(headers["Authorization"].split()[1])
    return int(db.scalar(select(func.count()).select_from(Job).where(Job.owner == key_id)) or 0)


def test_runs_in_flight_are_capped_per_key(
    api: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    quota(monkeypatch, runs_in_flight=4)
    alice, bob = bearer(db, "alice"), bearer(db, "bob")
    assert api.post("/v1/jobs", json={**BODY, "restarts": 3}, headers=alice).status_code == 202
    over = api.post("/v1/jobs", json={**BODY, "restarts": 2}, headers=alice)
    assert over.status_code == 429, over.text
    assert "COGRL_QUOTA_RUNS_IN_FLIGHT" in over.json()["detail"] and "4" in over.json()["detail"]
    assert over.headers["x-cogrl-quota"] == "runs_in_flight"
    assert jobs_of(db, alice) == 1  # refused before any row was written
    assert api.post("/v1/jobs", json={**BODY, "restarts": 1}, headers=alice).status_code == 202
    # Another key's share is its own.
    assert api.post("/v1/jobs", json={**BODY, "restarts": 4}, headers=bob).status_code == 202
    # Runs that are over no longer count.
    db.execute(update(Run).where(Run.status == "queued").values(status="succeeded"))
    assert api.post("/v1/jobs", json={**BODY, "restarts": 4}, headers=alice).status_code == 202


def test_agent_steps_in_flight_count_team_size_and_steps_left(
    api: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    quota(monkeypatch, agent_steps=100_000)
    alice = bearer(db, "alice")
    # formation-5: 3 restarts x 6,000 env steps x 5 agents = 90,000 agent-steps.
    first = api.post(
        "/v1/jobs", json={**BODY, "budget": {"env_steps": 6000}, "restarts": 3}, headers=alice
    )
    assert first.status_code == 202, first.text
    over = api.post("/v1/jobs", json=BODY, headers=alice)  # + 1 x 1,000 x 5 = 95,000: fits
    assert over.status_code == 202
    big = api.post("/v1/jobs", json={**BODY, "budget": {"env_steps": 2000}}, headers=alice)
    assert big.status_code == 429, big.text
    detail = big.json()["detail"]
    assert "COGRL_QUOTA_AGENT_STEPS" in detail and "100,000" in detail and "95,000" in detail
    # Steps a run has done are no longer in flight.
    db.execute(update(Run).where(Run.job_id == first.json()["id"]).values(env_steps=3000))
    assert (
        api.post(
            "/v1/jobs", json={**BODY, "budget": {"env_steps": 2000}}, headers=alice
        ).status_code
        == 202
    )


def test_in_flight_sums_per_scenario_what_a_run_by_run_sum_gives(api: TestClient, db: Any) -> None:
    from app.jobs.quotas import in_flight
    from app.models import Spec

    alice = bearer(db, "alice")
    for preset_name, restarts in (("formation-5", 2), ("formation-15", 1), ("formation-5", 1)):
        body = {"preset": preset_name, "budget": {"env_steps": 1000}, "restarts": restarts}
        assert api.post("/v1/jobs", json=body, headers=alice).status_code == 202
    key_id = keys.key_id_of(alice["Authorization"].split()[1])
    runs = db.scalars(select(Run).join(Job).where(Job.owner == key_id).order_by(Run.id)).all()
    # One run partly done, one past its cap (counts 0 left), one over (not in flight).
    runs[0].env_steps, runs[1].env_steps, runs[2].status = 400, 5000, "succeeded"
    db.flush()
    expected = [
        max(r.job.budget_env_steps - (r.env_steps or 0), 0)
        * db.get(Spec, r.job.spec_id).body["n_agents"]
        for r in runs
        if r.status in ("queued", "running")
    ]
    assert in_flight(db, key_id) == (len(expected), sum(expected)) and len(expected) == 3


def test_the_issue_s_ten_day_job_is_refused(api: TestClient, db: Any) -> None:
    """5,000,000 env steps, 16 restarts, 200 agents: refused at the defaults, before any row."""
    alice = bearer(db, "alice")
    resp = api.post(
        "/v1/jobs",
        json={
            "task": {"kind": "formation", "n_agents": 200},
            "environment": {"map_size": 20.0, "n_obstacles": 0},
            "budget": {"env_steps": 5_000_000},
            "restarts": 16,
        },
        headers=alice,
    )
    assert resp.status_code == 422, resp.text  # the time limit is judged before the quotas
    assert "COGRL_JOB_TIME_LIMIT_S" in resp.text
    assert jobs_of(db, alice) == 0


def test_jobs_a_day(api: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    quota(monkeypatch, jobs_per_day=2)
    alice = bearer(db, "alice")
    for _ in range(2):
        assert api.post("/v1/jobs", json=BODY, headers=alice).status_code == 202
    over = api.post("/v1/jobs", json=BODY, headers=alice)
    assert over.status_code == 429
    assert "COGRL_QUOTA_JOBS_PER_DAY" in over.json()["detail"]
    assert 0 < int(over.headers["retry-after"]) <= 24 * 3600
    # A job older than a day no longer counts.
    key_id = keys.key_id_of(alice["Authorization"].split()[1])
    db.execute(
        update(Job).where(Job.owner == key_id).values(created_at=utcnow() - timedelta(hours=25))
    )
    assert api.post("/v1/jobs", json=BODY, headers=alice).status_code == 202


def test_zero_turns_a_quota_off(api: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    quota(monkeypatch, runs_in_flight=0, jobs_per_day=0)
    alice = bearer(db, "alice")
    for _ in range(3):
        assert api.post("/v1/jobs", json={**BODY, "restarts": 16}, headers=alice).status_code == 202


def test_a_budget_the_time_limit_cannot_hold_is_422(
    api: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COGRL_JOB_TIME_LIMIT_S", "600")
    get_settings.cache_clear()
    alice = bearer(db, "alice")
    fits = budgets.steps_within(
        "crl_cbam", 5, 600, eval_env_steps=30 * preset("formation-5").max_steps
    )
    ok = api.post("/v1/jobs", json={**BODY, "budget": {"env_steps": fits}}, headers=alice)
    assert ok.status_code == 202, ok.text
    resp = api.post("/v1/jobs", json={**BODY, "budget": {"env_steps": fits + 1000}}, headers=alice)
    assert resp.status_code == 422, resp.text
    err = resp.json()["errors"][0]
    assert err["loc"] == ["body", "budget", "env_steps"]
    assert "COGRL_JOB_TIME_LIMIT_S" in err["msg"] and f"{fits:,}" in err["msg"]
    # Without a budget the proposal's cap is cut to what the limit holds, and says so.
    auto = api.post("/v1/jobs", json={"preset": "containment-14"}, headers=alice)
    assert auto.status_code == 202, auto.text
    proposal = auto.json()["selection"]["budget"]
    assert proposal["capped_by"] == "COGRL_JOB_TIME_LIMIT_S", proposal
    c14 = preset("containment-14")
    assert budgets.wall_s("crl_cbam", 14, proposal["cap"], 30 * c14.max_steps) <= 600
    # Faster workers hold more.
    monkeypatch.setenv("COGRL_WORKER_SPEED", "4")
    get_settings.cache_clear()
    again = api.post("/v1/jobs", json={**BODY, "budget": {"env_steps": fits + 1000}}, headers=alice)
    assert again.status_code == 202, again.text


def test_the_client_raises_a_quota_at_once_instead_of_retrying(
    api: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cogrl import Client, QuotaExceeded

    quota(monkeypatch, runs_in_flight=1)
    headers = bearer(db, "alice")
    waits: list[float] = []
    client = Client(
        "https://testserver", headers["Authorization"].split()[1], transport=api._transport
    )
    client._sleep = waits.append  # type: ignore[method-assign]
    client.submit(preset="formation-5", env_steps=1000)
    with pytest.raises(QuotaExceeded, match="COGRL_QUOTA_RUNS_IN_FLIGHT"):
        client.submit(preset="formation-5", env_steps=1000)
    assert waits == []  # not retried
