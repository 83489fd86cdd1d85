"""Faults injected into real processes: workers killed (-9) and stopped (SIGTERM), a broker
restarted and taken away, messages delivered twice, a job that always crashes, two beats.

Every process is real: uvicorn, Celery workers (prefork, as deployed), `cogrl beat`, a private
redis-server without persistence (as CI runs it) and PostgreSQL. Each test asserts what must
hold; the time each recovery took is recorded as a figure for docs/reliability.md, never asserted.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, func, select, text, update
from sqlalchemy.orm import Session

from app.models import CaseResult, Job, PolicyRecord, Run, ScheduleTick
from tests.conftest import ROOT, TINY_HP, Stack, new_stack, wait_for
from tests.faults import PrivateRedis, measure

pytestmark = pytest.mark.chaos

# Fast clocks so faults are noticed in seconds (production: 10 s, 60 s, 30 s, 60 s).
CHAOS_ENV = dict(
    COGRL_HEARTBEAT_INTERVAL_S="1",
    COGRL_HEARTBEAT_TIMEOUT_S="6",
    COGRL_REAPER_INTERVAL_S="1",
    COGRL_REDISPATCH_AFTER_S="4",
    COGRL_MAX_ATTEMPTS="3",
)
BUDGET = 1500  # env steps: checkpoints every ~150 (a tenth), a few seconds of training each
FIGURES = ROOT / "bench" / "out" / "reliability.jsonl"


def record(fault: str, **figures: Any) -> None:
    FIGURES.parent.mkdir(parents=True, exist_ok=True)
    with FIGURES.open("a") as f:
        f.write(json.dumps({"fault": fault, **figures}) + "\n")


@pytest.fixture(scope="module")
def redis_server() -> Iterator[PrivateRedis]:
    r = PrivateRedis()
    r.start()
    yield r
    r.stop()


@pytest.fixture(scope="module")
def chaos(tmp_path_factory: pytest.TempPathFactory, redis_server: PrivateRedis) -> Iterator[Stack]:
    with new_stack(tmp_path_factory.mktemp("chaos"), broker_url=redis_server.url, **CHAOS_ENV) as s:
        s.start_api()
        s.start_beat()
        s.start_worker()
        s.db = create_engine(s.env["DATABASE_URL"])  # type: ignore[attr-defined]
        yield s
        s.db.dispose()  # type: ignore[attr-defined]


def job_body(budget: int = BUDGET, **extra: Any) -> dict[str, Any]:
    return {
        "preset": "formation-5",
        "hyperparameters": TINY_HP,
        "budget": {"env_steps": budget},
        "restarts": 1,
        "eval_episodes": 3,
        **extra,
    }


def submit(s: Stack, **kw: Any) -> str:
    resp = httpx.post(f"{s.url}/v1/jobs", json=job_body(**kw), timeout=60)
    assert resp.status_code == 202, resp.text
    return resp.json()["id"]


def run_of(s: Stack, job_id: str) -> Run:
    with Session(s.db) as session:  # type: ignore[attr-defined]
        return session.scalars(select(Run).where(Run.job_id == job_id)).one()


def finished(s: Stack, job_id: str, timeout: float = 300) -> Job:
    def done() -> Job | None:
        with Session(s.db) as session:  # type: ignore[attr-defined]
            job = session.get(Job, job_id)
            return job if job.status in ("succeeded", "failed", "cancelled") else None

    return wait_for(done, timeout, 0.3, f"job {job_id} to finish")


def one_effect(s: Stack, job_id: str) -> None:
    """A succeeded job has one policy per restart and filed exactly one case result."""
    with Session(s.db) as session:  # type: ignore[attr-defined]
        job = session.get(Job, job_id)
        assert job.status == "succeeded", (job.error, s.log("worker")[-3000:])
        policies = session.scalar(
            select(func.count()).select_from(PolicyRecord).where(PolicyRecord.job_id == job_id)
        )
        results = session.scalar(
            select(func.count()).select_from(CaseResult).where(CaseResult.job_id == job_id)
        )
        assert (policies, results) == (job.restarts, 1)
        assert job.result["case"]["id"]


def requeued(s: Stack) -> int:
    """Ticks in which the reaper requeued for silence, from its own log lines."""
    return sum(
        "reaper ticks" in line and "'requeued': 1" in line for line in s.log("beat").splitlines()
    )


def checkpointed(s: Stack, job_id: str, past: int = 2) -> Run:
    """Wait until the run is training past its `past`-th checkpoint (a tenth of the budget each)."""
    return wait_for(
        lambda: (r := run_of(s, job_id)).checkpoint_id and r.env_steps >= past * BUDGET // 10 and r,
        240,
        0.1,
        "a checkpoint",
    )


def resumed(s: Stack, job_id: str, attempt: int, since: float) -> tuple[Run, float]:
    run = wait_for(
        lambda: (r := run_of(s, job_id)).status == "running" and r.attempts == attempt and r,
        240,
        0.05,
        f"attempt {attempt} to start",
    )
    return run, measure(since)


def test_kill_9_of_the_pool_child_resumes_from_its_checkpoint(chaos: Stack) -> None:
    job_id = submit(chaos)
    before = checkpointed(chaos, job_id)
    [child] = chaos.children("worker")
    t0 = time.monotonic()
    os.kill(child, signal.SIGKILL)
    # Celery requeues the message (reject_on_worker_lost); the new pool child sees that the
    # holder's process is gone and takes the run over at once, without waiting for the reaper.
    _, recovered = resumed(chaos, job_id, 2, t0)
    job = finished(chaos, job_id)
    one_effect(chaos, job_id)
    run = run_of(chaos, job_id)
    assert run.attempts == 2 and run.progress["resumed_from"] > 0
    assert run.progress["resumed_from"] <= before.env_steps + BUDGET // 10
    record(
        "kill -9 of the pool child mid-training",
        recovered_s=recovered,
        attempts=run.attempts,
        resumed_from=run.progress["resumed_from"],
        status=job.status,
    )


def test_kill_9_of_worker_and_child_requeued_by_the_reaper(chaos: Stack) -> None:
    job_id = submit(chaos)
    checkpointed(chaos, job_id)
    t0 = time.monotonic()
    chaos.kill("worker", signal.SIGKILL)  # the whole group: the main process and its pool child
    chaos.start_worker()  # a supervisor restarts it; the dead one's message stays unacked in Redis
    _, recovered = resumed(chaos, job_id, 2, t0)
    job = finished(chaos, job_id)
    one_effect(chaos, job_id)
    run = run_of(chaos, job_id)
    assert run.attempts == 2 and run.progress["resumed_from"] > 0
    record(
        "kill -9 of the worker and its pool child",
        recovered_s=recovered,
        attempts=run.attempts,
        resumed_from=run.progress["resumed_from"],
        status=job.status,
    )


def test_sigterm_hands_the_running_job_back_to_the_queue(chaos: Stack) -> None:
    job_id = submit(chaos)
    checkpointed(chaos, job_id)
    proc = chaos.procs["worker"]
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)  # a deploy: the main process only, as docker stop does
    proc.wait(120)
    exited = measure(t0)
    del chaos.procs["worker"]
    run = run_of(chaos, job_id)
    assert run.status == "queued" and run.attempts == 0 and "preempted" in (run.error or "")
    chaos.start_worker()
    _, recovered = resumed(chaos, job_id, 1, t0)
    job = finished(chaos, job_id)
    one_effect(chaos, job_id)
    run = run_of(chaos, job_id)
    assert run.progress["resumed_from"] > 0 and run.attempts == 1
    record(
        "SIGTERM to the worker (deploy)",
        worker_exit_s=exited,
        recovered_s=recovered,
        attempts=run.attempts,
        resumed_from=run.progress["resumed_from"],
        status=job.status,
    )


def test_worker_dead_before_its_first_heartbeat_is_reaped(chaos: Stack) -> None:
    job_id = submit(chaos)
    # Kill the worker the moment it claims the run: before the heartbeat thread's first beat.
    claimed = wait_for(
        lambda: (r := run_of(chaos, job_id)).status == "running" and r, 240, 0.02, "the claim"
    )
    chaos.kill("worker", signal.SIGKILL)
    t0 = time.monotonic()

    def reaped() -> int:
        return sum(
            "reaper ticks" in line and "'requeued': 1" in line
            for line in chaos.log("beat").splitlines()
        )

    reaped_before = reaped()
    assert run_of(chaos, job_id).heartbeat_at == claimed.heartbeat_at  # no beat after the claim
    chaos.start_worker()
    _, recovered = resumed(chaos, job_id, 2, t0)
    job = finished(chaos, job_id)
    one_effect(chaos, job_id)
    assert reaped() == reaped_before + 1  # the reaper requeued it, not a redelivery
    record(
        "worker dies before its first heartbeat",
        recovered_s=recovered,
        attempts=run_of(chaos, job_id).attempts,
        status=job.status,
    )


def test_a_message_taken_and_never_acked_is_sent_again(chaos: Stack) -> None:
    """A worker that took the message and died before its claim: the message sits unacked."""
    from kombu import Connection

    chaos.kill("worker", signal.SIGKILL)
    job_id = submit(chaos)
    with Connection(chaos.env["BROKER_URL"]) as conn:
        q = conn.SimpleQueue(chaos.env["COGRL_QUEUE"], no_ack=False)
        msg = q.get(timeout=10)  # delivered, never acknowledged: kept in Redis's unacked set
        assert msg.headers["task"] == "cogrl.train_run"
        t0 = time.monotonic()
        chaos.start_worker()
        _, recovered = resumed(chaos, job_id, 1, t0)
        job = finished(chaos, job_id)
        q.close()
    one_effect(chaos, job_id)
    assert "sending them again" in chaos.log("beat")
    record(
        "message delivered to a worker that died before claiming",
        recovered_s=recovered,
        status=job.status,
    )


def test_redis_restarted_with_jobs_queued_and_running(
    chaos: Stack, redis_server: PrivateRedis
) -> None:
    ids = [submit(chaos) for _ in range(3)]
    wait_for(lambda: run_of(chaos, ids[0]).status == "running", 240, 0.1, "the first job to run")
    assert run_of(chaos, ids[2]).status == "queued"
    lost_before = chaos.log("beat").count("the broker lost")
    t0 = time.monotonic()
    redis_server.restart()  # no persistence: both queued messages are gone
    wait_for(
        lambda: chaos.log("beat").count("the broker lost") > lost_before,
        120,
        0.1,
        "the reaper to resend",
    )
    recovered = measure(t0)
    jobs_ = [finished(chaos, i) for i in ids]
    for i in ids:
        one_effect(chaos, i)
    attempts = [run_of(chaos, i).attempts for i in ids]
    assert all(a <= 2 for a in attempts)
    record(
        "Redis restarted with jobs queued and running",
        jobs=len(ids),
        lost=0,
        resent_after_s=recovered,
        all_done_s=measure(t0),
        attempts=attempts,
        statuses=[j.status for j in jobs_],
    )


def test_redis_down_during_submit_accepts_and_runs_later(
    chaos: Stack, redis_server: PrivateRedis
) -> None:
    redis_server.stop()
    try:
        t0 = time.monotonic()
        resp = httpx.post(f"{chaos.url}/v1/jobs", json=job_body(), timeout=60)
        submit_s = measure(t0)
        assert resp.status_code == 202 and resp.json()["status"] == "queued"
        job_id = resp.json()["id"]
        assert run_of(chaos, job_id).dispatched_at is None  # held in the database, not lost
        assert httpx.get(f"{chaos.url}/readyz", timeout=30).json()["broker"] is False
        time.sleep(3)
    finally:
        redis_server.start()
    t1 = time.monotonic()
    _, recovered = resumed(chaos, job_id, 1, t1)
    job = finished(chaos, job_id)
    one_effect(chaos, job_id)
    record(
        "Redis down during a submit",
        http_status=resp.status_code,
        submit_s=submit_s,
        recovered_after_redis_back_s=recovered,
        status=job.status,
    )


def test_the_same_message_delivered_twice_has_one_effect(chaos: Stack) -> None:
    from app.queue import TRAIN_RUN, make_celery
    from app.settings import Settings

    sender = make_celery(
        Settings(broker_url=chaos.env["BROKER_URL"], queue=chaos.env["COGRL_QUEUE"])
    )
    chaos.start_worker("worker2")
    try:
        job_id = submit(chaos)
        run = wait_for(
            lambda: (r := run_of(chaos, job_id)).status == "running" and r, 240, 0.1, "training"
        )
        sender.send_task(TRAIN_RUN, args=[run.id], queue=chaos.env["COGRL_QUEUE"])  # while it runs
        finished(chaos, job_id)
        sender.send_task(
            TRAIN_RUN, args=[run.id], queue=chaos.env["COGRL_QUEUE"]
        )  # after it finished
        wait_for(
            lambda: (chaos.log("worker") + chaos.log("worker2")).count("'skipped'") >= 2,
            120,
            0.3,
            "both copies to be skipped",
        )
    finally:
        chaos.stop("worker2")
    one_effect(chaos, job_id)
    assert run_of(chaos, job_id).attempts == 1
    record("the same task message delivered twice", deliveries=3, effects=1)


def test_a_job_that_always_crashes_is_capped_and_the_queue_flows(chaos: Stack) -> None:
    chaos.stop("worker")  # so the jobs below wait in the queue until they are set up
    # A job whose training cannot start (its stored hyperparameters no longer parse),
    bad = submit(chaos, budget=10**6)
    with Session(chaos.db) as session, session.begin():  # type: ignore[attr-defined]
        session.execute(
            update(Job).where(Job.id == bad).values(hyperparameters={"no_such_parameter": 1})
        )
    # a job whose worker process dies every time it runs it, and a good one behind them.
    poison = submit(chaos, budget=10**6)
    good = submit(chaos)
    chaos.start_worker()
    kills = 0
    t0 = time.monotonic()
    while kills < 3:  # kill the pool child each time it starts the poison job
        run = run_of(chaos, poison)
        children = chaos.children("worker")
        if (
            run.status == "running"
            and run.attempts > kills
            and children
            and f":{children[0]}:" in (run.worker or "")
        ):
            os.kill(children[0], signal.SIGKILL)
            kills += 1
        assert time.monotonic() - t0 < 400, "the poison job never ran three times"
        time.sleep(0.05)
    # Hyperparameters that do not parse fail the same way every time: failed at once, not
    # retried; a worker that dies is retried up to COGRL_MAX_ATTEMPTS.
    for job_id, words, attempts in (
        (bad, "no_such_parameter", 1),
        (poison, "gave up after 3 attempt", 3),
    ):
        job = finished(chaos, job_id)
        run = run_of(chaos, job_id)
        assert job.status == "failed" and run.status == "failed" and run.attempts == attempts, (
            run.error,
            job.error,
        )
        assert words in job.error, job.error
    finished(chaos, good)
    one_effect(chaos, good)
    record(
        "a job that always crashes (bad input, not retried / killed worker)",
        attempts=[1, 3],
        status="failed",
        queue_after="next job succeeded",
    )


def test_two_beats_and_a_restarted_beat_tick_once_each(chaos: Stack) -> None:
    def slots() -> list[int]:
        with Session(chaos.db) as session:  # type: ignore[attr-defined]
            return list(
                session.scalars(
                    select(ScheduleTick.slot)
                    .where(ScheduleTick.name == "reap")
                    .order_by(ScheduleTick.slot)
                )
            )

    start = max(slots(), default=0)
    chaos.start_beat("beat2")
    time.sleep(6)
    chaos.kill("beat", signal.SIGKILL)
    time.sleep(3)
    chaos.kill("beat2", signal.SIGKILL)  # no beat at all for a while: those ticks are due later
    time.sleep(4)
    t0 = time.monotonic()
    chaos.start_beat("beat")
    wait_for(
        lambda: max(slots()) >= int(time.time()) - 1 and max(slots()), 60, 0.2, "ticks to resume"
    )
    recovered = measure(t0)
    chaos.start_beat("beat2")
    time.sleep(4)
    got = [s for s in slots() if s > start]
    # None missed: every one-second slot from the first to the last was claimed.
    assert got == list(range(got[0], got[-1] + 1)), got
    # None twice: each claimed slot was run by exactly one reaper (logged by whoever won it).
    logged: list[int] = []
    for name in ("beat", "beat2"):
        for line in chaos.log(name).splitlines():
            if "reaper ticks " in line:
                logged += json.loads(line.split("reaper ticks ", 1)[1].split(":", 1)[0])
    logged = [s for s in logged if s > start]
    assert sorted(logged) == got, (sorted(logged)[:20], got[:20])
    record(
        "two beats, a beat killed and restarted, no beat for 4 s",
        ticks=len(got),
        duplicates=0,
        missed=0,
        caught_up_after_restart_s=recovered,
    )


WHOLE = {
    "runs stuck queued or running": "SELECT count(*) FROM runs WHERE status IN ('queued', 'running')",
    "succeeded jobs without a result, one case result and a policy per restart": "SELECT count(*) FROM jobs j WHERE j.status = 'succeeded' AND (j.result IS NULL OR (SELECT count(*) "
    "FROM case_results c WHERE c.job_id = j.id) <> 1 OR (SELECT count(*) FROM policies p WHERE p.job_id = j.id) "
    "<> j.restarts)",
    "runs with two policies": "SELECT count(*) FROM (SELECT run_id FROM policies GROUP BY run_id HAVING count(*) > 1) d",
    "cases without a result": "SELECT count(*) FROM cases c WHERE NOT EXISTS "
    "(SELECT 1 FROM case_results r WHERE r.case_id = c.id)",
}


def assert_whole(engine: Any) -> None:
    """Nothing half-written, nothing stuck, nothing twice."""
    with engine.connect() as conn:
        found = {what: conn.execute(text(q)).scalar() for what, q in WHOLE.items()}
    assert all(n == 0 for n in found.values()), found


def test_database_state_is_whole(chaos: Stack) -> None:
    """After every fault above."""
    assert_whole(chaos.db)  # type: ignore[attr-defined]
