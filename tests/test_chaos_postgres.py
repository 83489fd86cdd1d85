"""PostgreSQL taken away under a running job: connections killed, then the server restarted.

A private cluster (tests/faults.py), so the shared server is never touched. Requests may fail
while the database is gone, with 503 and Retry-After, never a 500; afterwards everything answers
again, the job finishes, and nothing is half-written.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import create_engine, text

from tests.conftest import Stack, new_stack, wait_for
from tests.faults import PrivatePostgres, measure
from tests.test_chaos import (
    CHAOS_ENV,
    assert_whole,
    checkpointed,
    finished,
    job_body,
    one_effect,
    record,
    requeued,
    run_of,
    submit,
)

pytestmark = pytest.mark.chaos


@pytest.fixture(scope="module")
def pg_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, PrivatePostgres]]:
    pg = PrivatePostgres()
    pg.start()
    try:
        url = pg.create_database("cogrl_chaos")
        with new_stack(tmp_path_factory.mktemp("pgchaos"), database_url=url, **CHAOS_ENV) as s:
            s.start_api()
            s.start_beat()
            s.start_worker()
            s.db = create_engine(url, pool_pre_ping=True)  # type: ignore[attr-defined]
            yield s, pg
            s.db.dispose()  # type: ignore[attr-defined]
    finally:
        pg.remove()


def probe(s: Stack, job_id: str, seconds: float) -> list[tuple[float, int]]:
    """GET the job (and submit one) every 0.1 s for a while: (time, status) of each answer."""
    seen = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        try:
            code = httpx.get(f"{s.url}/v1/jobs/{job_id}", timeout=10).status_code
        except httpx.HTTPError:
            code = -1
        seen.append((time.monotonic() - t0, code))
        time.sleep(0.1)
    return seen


def recovery(seen: list[tuple[float, int]]) -> float:
    """Seconds from the first failed answer to the first good one after it (0 if none failed)."""
    failed = [t for t, c in seen if c != 200]
    if not failed:
        return 0.0
    return round(min(t for t, c in seen if c == 200 and t > failed[0]) - failed[0], 2)


def test_connections_killed_then_server_restarted(pg_stack: tuple[Stack, PrivatePostgres]) -> None:
    s, pg = pg_stack
    job_id = submit(s, budget=3000)
    checkpointed(s, job_id, past=1)

    killed = pg.terminate_backends("cogrl_chaos")
    after_kill = probe(s, job_id, 3)
    assert {c for _, c in after_kill} <= {200, 503}, after_kill
    assert after_kill[-1][1] == 200

    submitted = {"accepted": 0, "refused": 0}

    def submit_now() -> None:  # 202 (the job is committed) or 503 (nothing was written)
        code = httpx.post(f"{s.url}/v1/jobs", json=job_body(budget=200), timeout=60).status_code
        assert code in (202, 503)
        submitted["accepted" if code == 202 else "refused"] += 1

    t0 = time.monotonic()
    pg.stop()  # a crash (immediate), down for a few seconds, then back
    down = probe(s, job_id, 3)
    submit_now()
    pg.start()
    restarted_in = measure(t0)
    back = probe(s, job_id, 4)
    during = down + back
    submit_now()
    assert {c for _, c in during} <= {200, 503}, during
    assert 503 in {c for _, c in down} and during[-1][1] == 200
    assert submitted["refused"] >= 1

    job = finished(s, job_id, 400)
    one_effect(s, job_id)
    with s.db.connect() as conn:  # type: ignore[attr-defined]
        total = conn.execute(text("SELECT count(*) FROM jobs")).scalar()
        assert total == 1 + submitted["accepted"]  # a refused submit left no job behind
        wait_for(
            lambda: (
                conn.execute(
                    text(
                        "SELECT count(*) FROM jobs WHERE status NOT IN "
                        "('succeeded', 'failed', 'cancelled')"
                    )
                ).scalar()
                == 0
                or conn.rollback()
            ),
            300,
            1.0,
            "every job to finish",
        )
    assert_whole(s.db)  # type: ignore[attr-defined]
    run = run_of(s, job_id)
    record(
        "PostgreSQL connections killed (pg_terminate_backend)",
        backends_killed=killed,
        api_recovered_s=recovery(after_kill),
        codes=sorted({c for _, c in after_kill}),
    )
    record(
        "PostgreSQL server down (crash) and started again mid-training",
        outage_s=restarted_in,
        api_answering_after_start_s=round(min(t for t, c in back if c == 200), 2),
        codes=sorted({c for _, c in during}),
        submits=submitted,
        job=job.status,
        attempts=run.attempts,
    )


OUTAGE_S = (
    90.0  # past the old 60 s patience of the worker's database steps, and 15 of the 6 s timeouts
)


def test_postgres_down_for_90_s_mid_training_fails_no_run(
    pg_stack: tuple[Stack, PrivatePostgres],
) -> None:
    """Training goes on without the database; its result waits for it; the reaper, back, gives
    the run a heartbeat timeout to beat before it judges it (worker.tasks.Watch)."""
    s, pg = pg_stack
    job_id = submit(s)
    checkpointed(s, job_id, past=1)
    requeued_before = requeued(s)
    t0 = time.monotonic()
    pg.stop()
    # Down until training has finished and the result is waiting for the database, and at least
    # OUTAGE_S: so both the beats and the result write outlast the old patience.
    wait_for(
        lambda: "result: database unavailable" in s.log("worker"), 240, 0.5, "the result to wait"
    )
    trained_during_outage_s = measure(t0)
    time.sleep(max(0.0, OUTAGE_S - (time.monotonic() - t0)))
    pg.start()
    outage = measure(t0)
    job = finished(s, job_id, 300)
    filed_after_back = round(measure(t0) - outage, 2)
    one_effect(s, job_id)
    run = run_of(s, job_id)
    assert (run.status, run.attempts, run.error) == ("succeeded", 1, None)
    assert run.progress["resumed_from"] == 0  # trained once, start to end
    assert requeued(s) == requeued_before  # the reaper requeued nothing
    assert "reaper: database unavailable" in s.log("beat")
    assert "result: database back after" in s.log("worker")
    assert_whole(s.db)  # type: ignore[attr-defined]
    record(
        "PostgreSQL down for 90 s mid-training",
        outage_s=outage,
        trained_and_evaluated_during_outage_s=trained_during_outage_s,
        job_succeeded_after_back_s=filed_after_back,
        attempts=run.attempts,
        requeued=0,
        job=job.status,
    )
