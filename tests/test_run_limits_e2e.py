"""Runs that a retry would repeat fail at once, with their reason: a real worker
process on PostgreSQL and Redis, Celery's soft time limit as deployed.

Before, a soft time limit was a crash to retry (each retry another full time limit of a worker,
for a run that would hit it again), and so were hyperparameters that do not parse.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import create_engine, select, update
from sqlalchemy.orm import Session

from app.models import Job, Run
from tests.conftest import TINY_HP, Stack, new_stack, wait_for

pytestmark = pytest.mark.e2e

# Long enough for the small job to finish well inside it on a slow, loaded host (600 env steps
# took over 5 s on one), far too short for the long one.
TIME_LIMIT_S = 20


@pytest.fixture(scope="module")
def limited(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    # A tiny time limit, and workers taken to be fast enough that the API's wall-time check
    # (app.jobs.quotas.check_wall_time) lets a long budget in: the worker's limit is what is tried.
    with new_stack(
        tmp_path_factory.mktemp("limits"),
        COGRL_JOB_TIME_LIMIT_S=str(TIME_LIMIT_S),
        COGRL_WORKER_SPEED="1000",
    ) as s:
        s.start_api()
        yield s


def submit(s: Stack, env_steps: int) -> str:
    body = {
        "preset": "formation-5",
        "hyperparameters": TINY_HP,
        "budget": {"env_steps": env_steps},
        "restarts": 1,
        "eval_episodes": 3,
    }
    resp = httpx.post(f"{s.url}/v1/jobs", json=body, timeout=30)
    assert resp.status_code == 202, resp.text
    return str(resp.json()["id"])


def finished(s: Stack, job_id: str) -> dict:
    def done() -> dict | None:
        job = httpx.get(f"{s.url}/v1/jobs/{job_id}", timeout=10).json()
        return job if job["status"] in ("succeeded", "failed", "cancelled") else None

    return wait_for(done, 180, 0.3, f"job {job_id} to finish")


def test_a_time_limit_and_bad_hyperparameters_fail_once_with_their_reason(
    limited: Stack,
) -> None:
    long = submit(limited, 1_000_000)  # far more than 5 s of training
    bad = submit(limited, 1000)
    engine = create_engine(limited.env["DATABASE_URL"])
    try:
        with Session(engine) as session, session.begin():
            # Stored hyperparameters that no longer parse (a registry change, an edited import).
            session.execute(
                update(Job).where(Job.id == bad).values(hyperparameters={"no_such_parameter": 1})
            )
        good = submit(limited, 600)
        limited.start_worker()
        for job_id, words in (
            (long, f"hit the time limit of {TIME_LIMIT_S} s (COGRL_JOB_TIME_LIMIT_S) at env step"),
            (bad, "no_such_parameter"),
        ):
            job = finished(limited, job_id)
            assert job["status"] == "failed", job
            assert words in job["error"] and "not retried" in job["error"], job["error"]
            with Session(engine) as session:
                run = session.scalars(select(Run).where(Run.job_id == job_id)).one()
            assert run.status == "failed" and run.attempts == 1, (
                run.attempts,
                run.error,
                limited.log("worker")[-4000:],
            )
        assert finished(limited, good)["status"] == "succeeded"  # the queue flowed behind them
    finally:
        engine.dispose()
