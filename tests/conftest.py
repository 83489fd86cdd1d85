"""Fixtures against the real things: a fresh PostgreSQL database built by `alembic upgrade head`,
a transaction rolled back per test, Redis as the broker, and real API and worker processes.

Every test session gets its own database and queue names, so sessions can run side by side.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
SESSION_ID = uuid.uuid4().hex[:10]
PG_SERVER = os.environ.get("COGRL_TEST_PG", "postgresql+psycopg://postgres@127.0.0.1:5432")
REDIS_URL = os.environ.get("COGRL_TEST_REDIS", "redis://127.0.0.1:6379/0")
TEST_DB = f"cogrl_test_{SESSION_ID}"
DATA_DIR = Path(tempfile.mkdtemp(prefix="cogrl-test-"))

# Settings are read once per process: fix them before anything imports the app.
os.environ.update(
    COGRL_PROFILE="test",
    DATABASE_URL=f"{PG_SERVER}/{TEST_DB}",
    BROKER_URL=REDIS_URL,
    COGRL_QUEUE=f"cogrl-test-{SESSION_ID}",
    COGRL_DATA_DIR=str(DATA_DIR),
    COGRL_TORCH_THREADS="1",
    # Starlette's TestClient sends `Host: testserver`; open mode answers only names it knows.
    COGRL_ALLOWED_HOSTS='["testserver"]',
)

# Tests that train in this process (test_jobs_service, test_learning_*) get one torch thread, as
# COGRL_TORCH_THREADS=1 gives the workers: torch's default of a thread per core thrashes on a
# shared machine (about ten times slower for these tiny networks when the cores are busy).
import torch  # noqa: E402

torch.set_num_threads(1)

# Tiny but real training: a few hundred env steps of the true learner.
TINY_HP: dict[str, Any] = {
    "n_envs": 4,
    "learning_starts": 100,
    "batch_size": 8,
    "channels": 8,
    "hidden": 32,
    "heads": 2,
    "head_dim": 8,
    "buffer_size": 2000,
}


def user_selection(
    spec: Any, hyperparameters: dict[str, Any], algorithm: str = "crl_cbam", **more: Any
) -> Any:
    """The selection of a job whose user named its algorithm: what tests insert jobs with."""
    from app.library.features import extract
    from app.library.schemas import Selection

    return Selection(
        algorithm=algorithm,
        hyperparameters=hyperparameters,
        source="user",
        reason="test",
        confidence=1.0,
        feature_version=2,
        features=extract(spec),
        **more,
    )


@pytest.fixture(scope="session")
def blob() -> bytes:
    """A real (tiny) crl_cbam policy file: the library stores weights, not a stand-in."""
    from learn.training import train
    from sim import preset

    return train(preset("formation-5"), "crl_cbam", dict(TINY_HP), 200, seed=1).policy_blob


def create_database(name: str) -> str:
    import psycopg

    with psycopg.connect(PG_SERVER.replace("+psycopg", "") + "/postgres", autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return f"{PG_SERVER}/{name}"


def drop_database(name: str) -> None:
    import psycopg

    with psycopg.connect(PG_SERVER.replace("+psycopg", "") + "/postgres", autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def delete_queue(queue: str) -> None:
    import redis

    r = redis.Redis.from_url(REDIS_URL)
    for key in r.scan_iter(match=f"*{queue}*"):
        r.delete(key)


@pytest.fixture(scope="session")
def database() -> Iterator[str]:
    url = create_database(TEST_DB)
    from app.migrate import migrate_database

    migrate_database(url)
    yield url
    from app.db import engine_for

    engine_for(url).dispose()
    drop_database(TEST_DB)
    delete_queue(os.environ["COGRL_QUEUE"])


@pytest.fixture(autouse=True)
def forget_what_the_process_believes() -> None:
    """Each test starts with empty in-process caches of the database (verified keys, served
    policies, spec rows): a row a rolled-back test made must not answer for the next."""
    from app.auth.keys import VERIFIED
    from app.policies.service import SERVING
    from app.scenarios.service import KNOWN

    VERIFIED.cache.forget(lambda _: True)
    SERVING.forget(lambda _: True)
    KNOWN.forget(lambda _: True)


@pytest.fixture
def db(database: str) -> Iterator[Any]:
    """A session inside a transaction that is rolled back after the test (commits become savepoints)."""
    from sqlalchemy.orm import Session

    from app.db import engine_for

    conn = engine_for(database).connect()
    outer = conn.begin()
    session = Session(bind=conn, join_transaction_mode="create_savepoint", expire_on_commit=False)
    yield session
    session.close()
    outer.rollback()
    conn.close()


@pytest.fixture
def lib(db: Any) -> Any:
    """The test's transaction with every case (and what hangs off cases) deleted: an empty library."""
    from sqlalchemy import delete

    from app.library.service import bump
    from app.models import Case, CaseEvent, CaseResult, Cycle

    for table in (CaseEvent, CaseResult, Cycle, Case):
        db.execute(delete(table))
    bump(db)
    return db


@contextmanager
def keyed_app(
    monkeypatch: pytest.MonkeyPatch, session: Any, *, hold_runs: bool = True, **env: str
) -> Iterator[Any]:
    """The app as production runs it (COGRL_AUTH=keys, and `env`), in process, its requests on
    `session`'s rolled-back transaction, seen from a remote client over https. `hold_runs`: the
    broker is never called, so runs wait in the database (for the reaper, in production)."""
    from fastapi.testclient import TestClient

    from app.db import get_session
    from app.main import create_app
    from app.settings import get_settings

    monkeypatch.setenv("COGRL_AUTH", "keys")
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    if hold_runs:
        monkeypatch.setattr("app.queue.dispatch", lambda run_id, to=None: False)
    get_settings.cache_clear()
    app = create_app()
    app.dependency_overrides[get_session] = lambda: (yield session)
    try:
        with TestClient(app, base_url="https://testserver", client=("203.0.113.7", 40000)) as c:
            yield c
    finally:
        get_settings.cache_clear()


@pytest.fixture
def keyed(monkeypatch: pytest.MonkeyPatch, db: Any) -> Iterator[Any]:
    """keyed_app on the test's transaction."""
    with keyed_app(monkeypatch, db) as c:
        yield c


@pytest.fixture
def client(db: Any) -> Iterator[Any]:
    """The ASGI app in process, its requests on the test's rolled-back transaction."""
    from fastapi.testclient import TestClient

    from app.db import get_session
    from app.main import create_app

    app = create_app()

    def session_override() -> Iterator[Any]:
        yield db

    app.dependency_overrides[get_session] = session_override
    with TestClient(app, client=("127.0.0.1", 50000)) as c:
        yield c


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(
    check: Callable[[], Any], timeout: float = 60.0, every: float = 0.3, what: str = "condition"
) -> Any:
    deadline = time.monotonic() + timeout
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = check()
            if last:
                return last
        except Exception as exc:  # the thing may not be up yet
            last = exc
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f}s waiting for {what}; last: {last!r}")


class Stack:
    """Real processes: uvicorn with the API and Celery workers, sharing one database and queue."""

    def __init__(self, env: dict[str, str], logdir: Path) -> None:
        self.env, self.logdir = env, logdir
        self.port = int(env["PORT"])
        self.url = f"http://127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(
        self, name: str, argv: list[str], env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        """`env`: variables for this process only, over the stack's."""
        log = open(self.logdir / f"{name}.log", "ab")
        proc = subprocess.Popen(
            argv,
            cwd=ROOT,
            env={**self.env, **(env or {})},
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.procs[name] = proc
        return proc

    def start_api(self) -> None:
        self.start(
            "api",
            [
                sys.executable,
                "-m",
                "uvicorn",
                "app.main:app",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
            ],
        )
        import httpx

        wait_for(
            lambda: httpx.get(self.url + "/healthz", timeout=1).status_code == 200,
            60,
            what="the API",
        )

    def start_worker(
        self, name: str = "worker", concurrency: int = 1, env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        argv = [
            sys.executable,
            "-m",
            "celery",
            "-A",
            "worker.celery_app",
            "worker",
            "-Q",
            self.env["COGRL_QUEUE"],
            "-c",
            str(concurrency),
            "--loglevel",
            "INFO",
            "--without-mingle",
            "--without-gossip",
            "-n",
            f"{name}@%h",
        ]
        proc = self.start(name, argv, env)
        wait_for(
            lambda: b"ready." in (self.logdir / f"{name}.log").read_bytes(),
            90,
            what=f"{name} to be ready",
        )
        return proc

    def start_beat(self, name: str = "beat") -> subprocess.Popen[bytes]:
        """`cogrl beat`: beat embedded in a one-process worker on the housekeeping queue."""
        argv = [
            sys.executable,
            "-m",
            "celery",
            "-A",
            "worker.celery_app",
            "worker",
            "-B",
            "-s",
            str(self.logdir / f"{name}-schedule"),
            "-Q",
            f"{self.env['COGRL_QUEUE']}-housekeeping",
            "--pool",
            "solo",
            "--loglevel",
            "INFO",
            "--without-mingle",
            "--without-gossip",
            "-n",
            f"{name}@%h",
        ]
        proc = self.start(name, argv)
        wait_for(
            lambda: b"ready." in (self.logdir / f"{name}.log").read_bytes(),
            90,
            what=f"{name} to be ready",
        )
        return proc

    def children(self, name: str) -> list[int]:
        """Pids of a process's children (a Celery worker's pool processes)."""
        out = subprocess.run(
            ["pgrep", "-P", str(self.procs[name].pid)], capture_output=True, text=True
        ).stdout
        return [int(p) for p in out.split()]

    def kill(self, name: str, sig: int = 9) -> None:
        """Signal a process's whole group (a worker and its pool child) and forget it."""
        proc = self.procs.pop(name)
        os.killpg(proc.pid, sig)
        proc.wait(30)

    def log(self, name: str) -> str:
        path = self.logdir / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, name: str, sig: int = 15, timeout: float = 30) -> None:
        proc = self.procs.pop(name, None)
        if proc is None or proc.poll() is not None:
            return
        os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait(10)

    def stop_all(self) -> None:
        for name in list(self.procs):
            self.stop(name)


@contextmanager
def new_stack(
    logdir: Path, *, broker_url: str = REDIS_URL, database_url: str | None = None, **env_extra: str
) -> Iterator[Stack]:
    """A migrated database of its own (on the shared server unless `database_url` is given), a
    queue of its own, and a Stack whose processes are stopped on the way out."""
    ident = uuid.uuid4().hex[:10]
    name = f"cogrl_e2e_{ident}"
    url = database_url or create_database(name)
    from app.migrate import migrate_database

    migrate_database(url)
    env = dict(
        os.environ,
        DATABASE_URL=url,
        BROKER_URL=broker_url,
        COGRL_QUEUE=f"cogrl-e2e-{ident}",
        COGRL_DATA_DIR=str(logdir),
        PORT=str(free_port()),
        COGRL_TORCH_THREADS="1",
        PYTHONUNBUFFERED="1",
        **env_extra,
    )
    s = Stack(env, logdir)
    try:
        yield s
    finally:
        s.stop_all()
        from app.db import engine_for

        engine_for(url).dispose()
        if database_url is None:
            drop_database(name)
        if broker_url == REDIS_URL:
            delete_queue(env["COGRL_QUEUE"])


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """API + one worker on PostgreSQL and Redis, with its own database and queue for the module."""
    with new_stack(tmp_path_factory.mktemp("stack")) as s:
        s.start_api()
        s.start_worker()
        yield s


class MemoryCheckpoint:
    """A checkpoint kept in memory (learn.common.Checkpoint), for training runs in a test."""

    def __init__(self, blob: bytes | None = None) -> None:
        self.blob = blob
        self.saves = 0

    def load(self) -> bytes | None:
        return self.blob

    def save(self, blob: bytes) -> None:
        self.blob = blob
        self.saves += 1
