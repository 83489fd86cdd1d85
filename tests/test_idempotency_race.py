"""Two submits racing on a scenario never seen before: no 500, and one job per key.

The interleaving is forced, not hoped for: the first request runs up to its commit and is held
there, holding its new spec row uncommitted; the second then runs until PostgreSQL makes its spec
insert wait on the first's row (seen in pg_stat_activity); then the first commits. Before the fix
the second's insert raised unique_violation outside the handler that catches a key's conflict, a
500; now the spec is looked up again, and the Idempotency-Key decides.
"""

from __future__ import annotations

import threading
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from sqlalchemy import delete, func, select, text
from sqlalchemy.orm import Session

from app.auth.service import Principal
from app.db import engine_for
from app.jobs import idempotency, service
from app.jobs.schemas import JobIn
from app.migrate import migrate_database
from app.models import IdempotencyKey, Job, Spec
from tests.conftest import create_database, drop_database, wait_for

Submit = Callable[[Session], Job]


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    name = f"cogrl_test_idem_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    migrate_database(url)
    yield url
    engine_for(url).dispose()
    drop_database(name)


def new_scenario() -> JobIn:
    """A formation no request has described yet (its map size is new)."""
    return JobIn.model_validate(
        {
            "task": {"kind": "formation", "n_agents": 5},
            "environment": {
                "map_size": round(4.0 + uuid.uuid4().int % 1000 / 1000, 3),
                "n_obstacles": 1,
            },
            "budget": {"env_steps": 1000},
        }
    )


def race(url: str, first: Submit, second: Submit) -> tuple[Any, Any]:
    """Run `first` up to its commit and hold it; run `second` until it waits on first's rows;
    then let first commit. Each outcome is the job id, or the exception raised."""
    engine = engine_for(url)
    held, release = threading.Event(), threading.Event()
    outcomes: dict[str, Any] = {}

    def run(name: str, submit: Submit, hold: bool) -> None:
        with Session(engine, expire_on_commit=False) as session:
            if hold:
                real_commit = session.commit

                def held_commit() -> None:
                    held.set()
                    release.wait(30)
                    real_commit()

                session.commit = held_commit  # type: ignore[method-assign]
            try:
                outcomes[name] = submit(session).id
            except Exception as exc:  # the 500 of the bug, if it came back
                session.rollback()
                outcomes[name] = exc

    a = threading.Thread(target=run, args=("first", first, True))
    a.start()
    assert held.wait(30), "the first request never reached its commit"
    b = threading.Thread(target=run, args=("second", second, False))
    b.start()

    def lock_waits() -> int:
        # A transaction of its own per look: PostgreSQL keeps one snapshot of pg_stat_activity per
        # transaction, so a look taken before the second request blocked would be seen forever.
        with engine.connect() as conn:
            return int(
                conn.execute(
                    text(
                        "SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
                        "AND wait_event_type = 'Lock'"
                    )
                ).scalar_one()
            )

    wait_for(
        lambda: lock_waits() == 1, 30, what="the second request to wait on the first's new spec row"
    )
    release.set()
    a.join(60)
    b.join(60)
    return outcomes["first"], outcomes["second"]


def with_key(principal: Principal, key: str, body: JobIn) -> Submit:
    return lambda session: idempotency.submit(
        session, body.submission(), idempotency.body_hash(body), principal, key
    )[0]


def without_key(principal: Principal, body: JobIn) -> Submit:
    def submit(session: Session) -> Job:
        job = service.create_job(
            session, body.submission(), owner=principal.key_id, viewer=principal
        )
        session.commit()
        return job

    return submit


def counts(url: str, body: JobIn) -> tuple[int, int]:
    """Specs of this scenario, and jobs on them."""
    from app.scenarios import service as specs

    digest = specs.spec_hash(specs.build(body))
    with Session(engine_for(url)) as s:
        n_specs = s.scalar(select(func.count()).select_from(Spec).where(Spec.hash == digest))
        n_jobs = s.scalar(
            select(func.count()).select_from(Job).join(Spec).where(Spec.hash == digest)
        )
    return int(n_specs or 0), int(n_jobs or 0)


def test_two_retries_with_one_key_on_a_new_scenario_answer_one_job(url: str) -> None:
    alice, body = Principal("alice", "submit"), new_scenario()
    first, second = race(url, with_key(alice, "retry-1", body), with_key(alice, "retry-1", body))
    assert isinstance(first, str) and isinstance(second, str), (first, second)
    assert first == second
    assert counts(url, body) == (1, 1)
    with Session(engine_for(url)) as s:
        assert s.scalar(select(IdempotencyKey.job_id).where(IdempotencyKey.key == "retry-1")) == (
            first
        )


def test_two_users_racing_on_one_new_scenario_get_two_jobs(url: str) -> None:
    body = new_scenario()
    first, second = race(
        url,
        with_key(Principal("alice", "submit"), "same", body),
        with_key(Principal("bob", "submit"), "same", body),
    )
    assert isinstance(first, str) and isinstance(second, str), (first, second)
    assert first != second
    assert counts(url, body) == (1, 2)


def test_plain_submits_racing_on_one_new_scenario_get_two_jobs(url: str) -> None:
    body, carol = new_scenario(), Principal("carol", "submit")
    first, second = race(url, without_key(carol, body), without_key(carol, body))
    assert isinstance(first, str) and isinstance(second, str), (first, second)
    assert first != second
    assert counts(url, body) == (1, 2)
    with Session(engine_for(url)) as s, s.begin():
        s.execute(delete(Job).where(Job.owner == "carol"))


def test_a_retry_that_waited_on_its_key_s_quota_answers_the_first_job(
    url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With a real key, the second request waits on the key's quota lock instead; once the
    first commits, its job fills the key's one place in flight. The retry must still answer
    that job (202), not a 429 for the quota its own first try used."""
    from app.auth import keys
    from app.settings import get_settings

    monkeypatch.setenv("COGRL_QUOTA_RUNS_IN_FLIGHT", "1")
    get_settings.cache_clear()
    try:
        with Session(engine_for(url)) as s, s.begin():
            key_id = keys.create_key(s, scope="submit", name="dave").id
        dave, body = Principal(key_id, "submit"), new_scenario()
        first, second = race(url, with_key(dave, "retry-q", body), with_key(dave, "retry-q", body))
        assert isinstance(first, str) and first == second, (first, second)
        assert counts(url, body) == (1, 1)
    finally:
        get_settings.cache_clear()
