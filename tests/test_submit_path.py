"""The submit route's path on real PostgreSQL and Redis: one transaction with its runs stamped as
sent, the messages in the queue, a refused send unstamped for the reaper, a new job's objects
equal to its rows though never read back, and spec rows read once per process but never
believed from a transaction that may roll back."""

from __future__ import annotations

import random
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import event, select
from sqlalchemy.orm import Session

from app import queue
from app.db import engine_for
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.main import create_app
from app.models import Job, Run
from app.scenarios import service as specs
from sim.spec import preset

BODY = {"preset": "formation-5", "budget": {"env_steps": 1000}, "restarts": 2}


@pytest.fixture
def api(database: str) -> Iterator[TestClient]:
    with TestClient(create_app(), client=("127.0.0.1", 50000)) as c:
        yield c


@pytest.fixture
def said(database: str) -> Iterator[list[str]]:
    """Every statement, BEGIN and COMMIT the engine sends, in order, while the test runs."""
    engine = engine_for(database)
    out: list[str] = []

    def statement(conn: Any, cursor: Any, sql: str, *_: Any) -> None:
        out.append(sql.split(None, 1)[0].upper())

    def begin(conn: Any) -> None:
        out.append("BEGIN")

    def commit(conn: Any) -> None:
        out.append("COMMIT")

    listeners = [("before_cursor_execute", statement), ("begin", begin), ("commit", commit)]
    for name, fn in listeners:
        event.listen(engine, name, fn)
    yield out
    for name, fn in listeners:
        event.remove(engine, name, fn)


def runs_of(database: str, job_id: str) -> list[Run]:
    with Session(engine_for(database)) as s:
        return list(s.scalars(select(Run).where(Run.job_id == job_id).order_by(Run.restart)))


def test_a_submit_is_one_transaction_and_its_runs_wait_in_the_queue(
    api: TestClient, said: list[str], database: str
) -> None:
    api.post("/v1/jobs", json=BODY)  # the scenario's row and the library's matrix, once
    said.clear()
    resp = api.post("/v1/jobs", json=BODY)
    assert resp.status_code == 202, resp.text
    assert said.count("BEGIN") == 1 and said.count("COMMIT") == 1, said
    assert said.count("UPDATE") == 0, said  # the sending was stamped in the runs' INSERT
    runs = runs_of(database, resp.json()["id"])
    assert len(runs) == 2 and all(r.dispatched_at is not None for r in runs)
    held = queue.held_runs()
    assert held is not None and {r.id for r in runs} <= held.ready


def test_a_run_the_broker_refuses_is_unstamped_for_the_reaper(
    api: TestClient, database: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The route's half; Redis stopped for real is tests/test_chaos.py's."""
    refused: list[str] = []

    def refuse(run_id: str, to: str | None = None) -> bool:
        refused.append(run_id)
        return False

    monkeypatch.setattr(queue, "dispatch", refuse)
    resp = api.post("/v1/jobs", json=BODY)
    assert resp.status_code == 202 and resp.json()["status"] == "queued"
    runs = runs_of(database, resp.json()["id"])
    assert sorted(refused) == sorted(r.id for r in runs)
    assert all(r.dispatched_at is None for r in runs)
    with Session(engine_for(database)) as s:
        waiting = {r.id for r in job_runs.undispatched_runs(s, older_than_s=-60)}
    assert {r.id for r in runs} <= waiting


def test_a_spec_row_is_read_once_and_then_believed(database: str, said: list[str]) -> None:
    spec = preset("formation-5").replace(map_size=round(random.uniform(2.0, 9.0), 6))
    engine = engine_for(database)
    with Session(engine) as s:
        first = specs.store(s, spec)
        first_id, body = first.id, first.body
        s.commit()
    with Session(engine) as s:
        assert specs.store(s, spec).id == first_id  # read by its hash, and kept
    said.clear()
    with Session(engine) as s:
        row = specs.store(s, spec)
        assert row.id == first_id and row.body == body
        assert "SELECT" not in said and "INSERT" not in said, said


def test_a_spec_row_of_a_transaction_that_rolls_back_is_never_believed(database: str) -> None:
    """Inserted, then found again by the same transaction, then rolled back: the next session
    must make the row anew, not answer with an id that never existed."""
    spec = preset("formation-5").replace(map_size=round(random.uniform(2.0, 9.0), 6))
    engine = engine_for(database)
    with Session(engine) as s:
        ghost = specs.store(s, spec).id
        assert specs.store(s, spec).id == ghost  # its own row, read back in its transaction
        s.rollback()
    with Session(engine) as s:
        row = specs.store(s, spec).id
        s.commit()
    assert row != ghost


@pytest.mark.parametrize("stamped", [False, True])
def test_a_new_job_as_made_in_memory_is_the_row_the_database_holds(
    database: str, stamped: bool
) -> None:
    """insert_job makes the job and its runs from the values it inserted, without reading them
    back: every column must be what a fresh session reads (the stamp, the database's clock,
    read when asked)."""
    engine = engine_for(database)
    body = JobIn(preset="formation-5", budget={"env_steps": 1000}, restarts=2)
    with Session(engine) as s:
        job = jobs.create_job(s, body.submission(), stamped=stamped)
        made = columns(job), [columns(r) for r in job.runs]
        s.commit()
    with Session(engine) as s:
        row = s.get(Job, made[0]["id"])
        assert row is not None
        assert (columns(row), [columns(r) for r in row.runs]) == made
    assert all((r["dispatched_at"] is not None) is stamped for r in made[1])


def columns(obj: Any) -> dict[str, Any]:
    return {c.key: getattr(obj, c.key) for c in type(obj).__table__.columns}
