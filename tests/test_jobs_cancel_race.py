"""A cancel racing a worker's claim of the same job must not deadlock (found by the dashboard's
browser test: the cancel answered 503 with PostgreSQL's "deadlock detected").

claim_run locks the run, then the job; cancel_job must take its locks in the same order. Here
the claim is held half done in one transaction while the cancel runs in another, then the claim
finishes: with the locks in the same order the cancel waits and both commit.
"""

from __future__ import annotations

import threading
import time
import uuid
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session

from app.db import engine_for
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.migrate import migrate_database
from app.models import Job, Run
from tests.conftest import create_database, drop_database


def test_a_cancel_racing_a_claim_does_not_deadlock() -> None:
    name = f"cogrl_test_race_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    try:
        migrate_database(url)
        engine = engine_for(url)
        with Session(engine) as s:
            job = jobs.create_job(
                s, JobIn(preset="formation-5", budget={"env_steps": 1000}).submission()
            )
            s.commit()
            job_id, run_id = job.id, job.runs[0].id
        worker = Session(engine)
        # The claim's first statement (claim_run): the run row is now locked by the worker.
        worker.execute(
            update(Run)
            .where(Run.id == run_id, Run.status == "queued")
            .values(status="running", worker="w")
        )
        outcome: dict[str, Any] = {}

        def cancel() -> None:
            with Session(engine) as s:
                try:
                    jobs.cancel_job(s, s.get(Job, job_id))
                    s.commit()
                    outcome["ok"] = True
                except Exception as exc:  # the deadlock, if the order were wrong
                    outcome["error"] = exc

        thread = threading.Thread(target=cancel)
        thread.start()
        time.sleep(
            1.5
        )  # the cancel is now waiting on a lock (PostgreSQL's deadlock_timeout is 1 s)
        try:
            # The claim's second statement: the job goes running (needs the job row).
            worker.execute(
                update(Job).where(Job.id == job_id, Job.status == "queued").values(status="running")
            )
            worker.commit()
        except Exception as exc:
            outcome["worker_error"] = exc
            worker.rollback()
        finally:
            worker.close()
        thread.join(30)
        assert outcome == {"ok": True}, outcome
        with Session(engine) as s:
            job = s.get(Job, job_id)
            assert (
                job.cancel_requested and job.status == "running"
            )  # the run stops at its next report
        engine.dispose()
    finally:
        drop_database(name)
