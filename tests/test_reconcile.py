"""What the reaper relies on: reading what the broker still holds, finding lost runs, claiming
schedule ticks once. Against the real Redis and the real filesystem transport."""

from __future__ import annotations

import uuid
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import update

from app import queue
from app.db import utcnow
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.models import Run, ScheduleTick
from app.self_learning.schedule import claim_ticks
from app.settings import get_settings
from tests.conftest import REDIS_URL, delete_queue


@pytest.fixture
def broker(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch, tmp_path: Any) -> Any:
    """Settings pointing at a fresh queue on the given broker, restored afterwards."""
    name = f"cogrl-reconcile-{uuid.uuid4().hex[:8]}"
    monkeypatch.setenv("COGRL_QUEUE", name)
    monkeypatch.setenv("BROKER_URL", request.param)
    monkeypatch.setenv("COGRL_DATA_DIR", str(tmp_path))
    get_settings.cache_clear()
    queue.celery_app.cache_clear()
    yield request.param
    get_settings.cache_clear()
    queue.celery_app.cache_clear()
    if request.param == REDIS_URL:
        delete_queue(name)


@pytest.mark.parametrize("broker", [REDIS_URL, "filesystem://"], indirect=True)
def test_held_runs_sees_the_messages_the_broker_holds(broker: str) -> None:
    ids = [uuid.uuid4().hex for _ in range(3)]
    for run_id in ids:
        assert queue.dispatch(run_id)
    held = queue.held_runs()
    assert held is not None and set(ids) <= held.ready
    if broker != REDIS_URL:
        return
    from kombu import Connection

    # A message delivered and never acknowledged (its worker died) moves to the unacked set.
    with Connection(broker) as conn:
        q = conn.SimpleQueue(get_settings().queue, no_ack=False)
        msg = q.get(timeout=5)
        taken = msg.payload[0][0] if isinstance(msg.payload, list) else None
        held = queue.held_runs()
        assert taken in held.unacked_since and taken not in held.ready
        assert held.unacked_since[taken] > utcnow().timestamp() - 60
        msg.ack()
        q.close()


@pytest.mark.parametrize("broker", [REDIS_URL, "filesystem://"], indirect=True)
def test_held_runs_sees_the_gpu_queue_too(broker: str) -> None:
    """A run waiting in the gpu queue is held, not lost: the reaper must not send it again."""
    on_gpu, on_cpu = uuid.uuid4().hex, uuid.uuid4().hex
    assert queue.dispatch(on_gpu, get_settings().gpu_queue_name) and queue.dispatch(on_cpu)
    held = queue.held_runs()
    assert held is not None and {on_gpu, on_cpu} <= held.ready


def test_lost_runs_are_the_old_queued_ones_the_broker_lacks(db: Any) -> None:
    job = jobs.create_job(
        db, JobIn(preset="formation-5", budget={"env_steps": 1000}, restarts=4).submission()
    )
    runs = sorted(job.runs, key=lambda r: r.restart)
    long_ago = utcnow() - timedelta(seconds=get_settings().redispatch_after_s + 30)
    db.execute(update(Run).where(Run.job_id == job.id).values(dispatched_at=long_ago))
    db.execute(update(Run).where(Run.id == runs[3].id).values(dispatched_at=utcnow()))  # just sent
    held = queue.Held(
        ready={runs[0].id},
        unacked_since={runs[1].id: utcnow().timestamp(), runs[2].id: long_ago.timestamp()},
    )
    lost = {r.id for r in job_runs.lost_runs(db, held)}
    # ready: held; freshly delivered: a worker is on it; delivered long ago and still queued: lost.
    assert lost == {runs[2].id}


def test_claim_ticks_once_each_and_catches_up(db: Any) -> None:
    name = f"test-{uuid.uuid4().hex[:8]}"
    assert claim_ticks(db, name, 10, now=1000.0) == [100]
    assert claim_ticks(db, name, 10, now=1005.0) == []  # the same tick: another beat already has it
    assert claim_ticks(db, name, 10, now=1042.0) == [101, 102, 103, 104]  # missed ticks are claimed
    assert claim_ticks(db, name, 10, now=1200.0, catch_up=3) == [118, 119, 120]
    assert claim_ticks(db, name, 10, now=1200.0) == []
    db.add(ScheduleTick(name=name, slot=121, claimed_by="another beat"))
    db.flush()
    assert claim_ticks(db, name, 10, now=1215.0) == []
