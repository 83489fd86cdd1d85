"""Liveness faults of the workers themselves: one stopped (SIGSTOP) past the heartbeat timeout and
resumed after another took its run over, and one whose clock is 70 s behind. (PostgreSQL down for
90 s is in tests/test_chaos_postgres.py, on its private cluster.)

Every write to the stack's database is logged by a trigger with the writer's application_name
(each worker gets its own through PGAPPNAME), so "writes nothing" is read from the database, not
from the worker's own account of itself.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from tests.conftest import Stack, new_stack, wait_for
from tests.faults import measure, shifted_clock
from tests.test_chaos import (
    BUDGET,
    CHAOS_ENV,
    checkpointed,
    finished,
    one_effect,
    record,
    requeued,
    run_of,
    submit,
)

pytestmark = pytest.mark.chaos

WRITE_LOG = """
CREATE TABLE chaos_writes (
    at timestamptz NOT NULL DEFAULT clock_timestamp(), app text, tbl text, op text
);
CREATE FUNCTION chaos_log_write() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    INSERT INTO chaos_writes (app, tbl, op)
    VALUES (current_setting('application_name'), TG_TABLE_NAME, TG_OP);
    RETURN NULL;
END $$;
DO $$
DECLARE t text;
BEGIN
    FOR t IN SELECT tablename FROM pg_tables
             WHERE schemaname = 'public' AND tablename NOT IN ('chaos_writes', 'alembic_version')
    LOOP
        EXECUTE format('CREATE TRIGGER chaos_log_write AFTER INSERT OR UPDATE OR DELETE ON %I '
                       'FOR EACH ROW EXECUTE FUNCTION chaos_log_write()', t);
    END LOOP;
END $$;
"""


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with new_stack(tmp_path_factory.mktemp("liveness"), **CHAOS_ENV) as s:
        s.db = create_engine(s.env["DATABASE_URL"])  # type: ignore[attr-defined]
        with s.db.begin() as conn:  # type: ignore[attr-defined]
            conn.execute(text(WRITE_LOG))
        s.start_api()
        s.start_beat()
        yield s
        s.db.dispose()  # type: ignore[attr-defined]


def writes_by(s: Stack, app: str) -> int:
    with s.db.connect() as conn:  # type: ignore[attr-defined]
        return conn.execute(
            text("SELECT count(*) FROM chaos_writes WHERE app = :app"), {"app": app}
        ).scalar_one()


def group_stopped(pgid: int) -> bool:
    pids = subprocess.run(["pgrep", "-g", str(pgid)], capture_output=True, text=True).stdout
    states = [
        Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] for p in pids.split()
    ]
    return bool(states) and all(st == "T" for st in states)


def stop_between_transactions(s: Stack, name: str) -> None:
    """SIGSTOP the worker's group at a moment none of its connections is inside a transaction.
    Frozen inside one, it would hold its run's row lock, which the reaper skips (SKIP LOCKED)
    until PostgreSQL ends the session: another fault (docs/reliability.md, known limits)."""
    pgid = s.procs[name].pid
    for _ in range(50):
        os.killpg(pgid, signal.SIGSTOP)
        wait_for(lambda: group_stopped(pgid), 10, 0.01, f"{name} to stop")
        time.sleep(0.2)  # a statement it sent before the stop finishes on the server
        with s.db.connect() as conn:  # type: ignore[attr-defined]
            busy = conn.execute(
                text(
                    "SELECT count(*) FROM pg_stat_activity WHERE application_name = :app "
                    "AND state <> 'idle'"
                ),
                {"app": name},
            ).scalar_one()
        if not busy:
            return
        os.killpg(pgid, signal.SIGCONT)
        time.sleep(0.13)
    raise AssertionError(f"{name} was inside a transaction at every stop")


def test_a_stopped_worker_resumed_after_a_takeover_writes_nothing(live: Stack) -> None:
    s = live
    for name in ("a", "b"):
        s.start_worker(name, env={"PGAPPNAME": name})
    try:
        job_id = submit(s, budget=2 * BUDGET)  # a checkpoint every 300 env steps
        checkpointed(s, job_id, past=2)
        children = {name: s.children(name)[0] for name in ("a", "b")}
        holder = run_of(s, job_id).worker or ""
        stopped, taker = ("a", "b") if f":{children['a']}:" in holder else ("b", "a")
        assert f":{children[stopped]}:" in holder
        requeued_before = requeued(s)
        stop_between_transactions(s, stopped)
        t0 = time.monotonic()
        run = wait_for(
            lambda: (
                (r := run_of(s, job_id)).status == "running"
                and f":{children[taker]}:" in (r.worker or "")
                and r
            ),
            120,
            0.1,
            "the taker to claim the run",
        )
        taken_over = measure(t0)
        assert run.attempts == 2 and requeued(s) == requeued_before + 1
        # The taker trains on past a checkpoint of its own before the stopped one wakes up.
        wait_for(
            lambda: run_of(s, job_id).env_steps >= run.env_steps + 2 * BUDGET // 10,
            120,
            0.1,
            "the taker to train on",
        )
        before = writes_by(s, stopped)
        t1 = time.monotonic()
        os.killpg(s.procs[stopped].pid, signal.SIGCONT)
        wait_for(
            lambda: "taken over by another worker; stopping" in s.log(stopped),
            60,
            0.1,
            "the resumed worker to stand down",
        )
        stood_down = measure(t1)
        job = finished(s, job_id)
        one_effect(s, job_id)
        assert writes_by(s, stopped) == before  # not one row written after it was superseded
        assert writes_by(s, taker) > 0
        final = run_of(s, job_id)
        assert final.attempts == 2 and f":{children[taker]}:" in (final.worker or "")
        assert final.progress["resumed_from"] > 0  # from the stopped worker's checkpoint
    finally:
        s.stop("a", sig=signal.SIGKILL)
        s.stop("b", sig=signal.SIGKILL)
    record(
        "worker stopped (SIGSTOP) past the heartbeat timeout, resumed after a takeover",
        taken_over_after_s=taken_over,
        stood_down_after_resume_s=stood_down,
        writes_after_superseded=0,
        attempts=final.attempts,
        resumed_from=final.progress["resumed_from"],
        status=job.status,
    )


LOG_TIME = re.compile(r"^\[(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),\d+: ", re.M)


def test_a_worker_70_s_behind_is_not_reaped(live: Stack, tmp_path: Path) -> None:
    s = live
    s.start_worker("skewed", env={**shifted_clock(-70, tmp_path), "PGAPPNAME": "skewed"})
    try:
        # Its clock really is off: the worker's log lines are stamped by it.
        stamp = LOG_TIME.findall(s.log("skewed"))[-1]
        skew = (datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S") - datetime.now()).total_seconds()
        assert -80 < skew < -60, skew
        requeued_before = requeued(s)
        job_id = submit(s)
        lags: list[float] = []

        def beat_lag() -> bool:
            """Seconds between the database's clock and the run's heartbeat, while it runs."""
            with s.db.connect() as conn:  # type: ignore[attr-defined]
                status, lag = conn.execute(
                    text(
                        "SELECT status, extract(epoch FROM statement_timestamp() - heartbeat_at) "
                        "FROM runs WHERE job_id = :j"
                    ),
                    {"j": job_id},
                ).one()
            if status == "running":
                lags.append(float(lag))
            return status not in ("queued", "running")

        wait_for(beat_lag, 300, 0.5, "the job to finish")
        job = finished(s, job_id)
        one_effect(s, job_id)
        run = run_of(s, job_id)
        assert run.attempts == 1 and requeued(s) == requeued_before
        assert len(lags) >= 5 and max(lags) < float(CHAOS_ENV["COGRL_HEARTBEAT_TIMEOUT_S"]), lags
        assert writes_by(s, "skewed") > 0
    finally:
        s.stop("skewed")
    record(
        "worker whose clock is 70 s behind",
        clock_offset_s=round(skew, 1),
        beat_lag_max_s=round(max(lags), 2),
        samples=len(lags),
        attempts=run.attempts,
        requeued=0,
        status=job.status,
    )
