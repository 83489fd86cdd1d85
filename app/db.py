"""Engine, sessions and the declarative base. The schema changes only through Alembic."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Sequence
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Any, TypeVar, cast

from sqlalchemy import (
    JSON,
    CursorResult,
    DateTime,
    Engine,
    Float,
    MetaData,
    Result,
    TypeDecorator,
    bindparam,
    create_engine,
    event,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.ext.compiler import compiles
from sqlalchemy.orm import DeclarativeBase, Session, sessionmaker
from sqlalchemy.orm.interfaces import ORMOption
from sqlalchemy.sql.compiler import SQLCompiler
from sqlalchemy.sql.functions import FunctionElement
from starlette.concurrency import run_in_threadpool

from app import timing
from app.settings import get_settings

# Stable constraint names across SQLite and PostgreSQL, so migrations can name what they drop.
NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

JSONType = JSON().with_variant(JSONB(), "postgresql")


class UTCDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes on both databases (SQLite would hand back naive ones)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)


T = TypeVar("T", bound=Base)
R = TypeVar("R")
_HEX = frozenset("0123456789abcdef")


def by_id(
    session: Session,
    model: type[T],
    ident: str,
    fresh: bool = False,
    options: Sequence[ORMOption] = (),
) -> T | None:
    """A row by its id. Ids are 32 lowercase hex digits; anything else (too long, `../`, NUL bytes)
    is simply not found, so it never reaches the database as a query parameter. `fresh`: read
    from the database even where the session holds the row, its eager-loaded relations too (one
    query each, where a refresh of each object would cost one per object). `options`: loader
    options for this read (`joinedload(...)`)."""
    if not is_id(ident):
        return None
    return session.get(model, ident, populate_existing=fresh, options=options)


def is_id(ident: str) -> bool:
    """Whether `ident` has the shape of our row ids: 32 lowercase hex digits."""
    return len(ident) == 32 and _HEX.issuperset(ident)


def rows_changed(result: Result[Any]) -> int:
    """The rows an UPDATE or DELETE matched. SQLAlchemy types `session.execute()` as a Result;
    for such a statement it is a CursorResult, which is where the rowcount lives."""
    return cast(CursorResult[Any], result).rowcount


def utcnow() -> datetime:
    return datetime.now(UTC)


class db_now(FunctionElement[datetime]):
    """The database's clock, in SQL: liveness (heartbeats, and the reaper's judgement of them)
    is stamped and judged by one clock, whatever the hosts' clocks say (docs/decisions.md, "One
    clock for liveness"). PostgreSQL's `statement_timestamp()`, not `now()`: `now()` is the
    transaction's start, which a long transaction would stamp as older than it is. SQLite has
    no server: its clock is the calling process's host, the one host of the embedded mode."""

    type = UTCDateTime()
    inherit_cache = True


class db_ago(FunctionElement[datetime]):
    """The database's clock `seconds` ago, to compare a stamp with in SQL (`heartbeat_at <
    db_ago(timeout)`). The seconds are a bound parameter, so cached statements stay right."""

    type = UTCDateTime()
    inherit_cache = True

    def __init__(self, seconds: float) -> None:
        super().__init__(bindparam(None, float(seconds), type_=Float()))


def _sqlite_now(*modifiers: str) -> str:
    """SQLite's 'now' (shifted by `modifiers`) as it keeps UTCDateTime: naive UTC text with six
    decimals ("2026-12-17 10:00:00.123456"). strftime's %f has three, so three zeros follow, and
    the text still sorts as the time does."""
    return "strftime('%Y-%m-%d %H:%M:%f000', 'now'" + "".join(f", {m}" for m in modifiers) + ")"


@compiles(db_now)
def _db_now(element: db_now, compiler: SQLCompiler, **kw: Any) -> str:
    return "statement_timestamp()"


@compiles(db_now, "sqlite")
def _db_now_sqlite(element: db_now, compiler: SQLCompiler, **kw: Any) -> str:
    return _sqlite_now()


@compiles(db_ago)
def _db_ago(element: db_ago, compiler: SQLCompiler, **kw: Any) -> str:
    return f"(statement_timestamp() - make_interval(secs => {compiler.process(element.clauses, **kw)}))"


@compiles(db_ago, "sqlite")
def _db_ago_sqlite(element: db_ago, compiler: SQLCompiler, **kw: Any) -> str:
    return _sqlite_now(f"printf('-%.6f seconds', {compiler.process(element.clauses, **kw)})")


def make_engine(url: str) -> Engine:
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _pragmas(dbapi_conn, _record) -> None:
            cur = dbapi_conn.cursor()
            # WAL lets the API read while the worker writes; foreign keys are off by default.
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            cur.close()

        timing.time_statements(engine)
        return engine
    # As many connections as the threads that serve sync routes (anyio's 40), so a request holding
    # a thread never waits for a connection held by a request waiting for a thread; a wait past
    # pool_timeout is overload, answered 503 (app.errors), not a 500 after 30 s. All 40 are kept
    # once opened (opened as needed): an overflow connection is closed at its return, and under
    # load that meant a new PostgreSQL backend, forked and authenticated, for most requests.
    engine = create_engine(url, pool_pre_ping=True, pool_size=40, max_overflow=0, pool_timeout=10)
    timing.time_statements(engine)
    return engine


@lru_cache
def engine_for(url: str) -> Engine:
    return make_engine(url)


def get_engine() -> Engine:
    return engine_for(get_settings().database_url)


def session_factory() -> sessionmaker[Session]:
    return _sessionmaker(get_engine())


@lru_cache
def _sessionmaker(engine: Engine) -> sessionmaker[Session]:
    # One per engine: a sessionmaker makes a Session subclass of its own, and a new class costs
    # SQLAlchemy's event registry a pass over its listeners, on every request (0.3 ms of a GET's
    # 7 on this host, docs/benchmarks.md, "API under load").
    return sessionmaker(bind=engine, expire_on_commit=False)


async def get_session() -> AsyncIterator[Session]:
    """A request's session: one commit on success, a rollback on failure.

    Async, so that only its end (the commit or rollback, and the connection's return to the
    pool, which talk to the database) takes a thread-pool hop: FastAPI runs a sync generator's
    start and end in the pool as two, and opening a session does no I/O. A session that holds
    no transaction at the end (it never asked, or `in_thread` committed it) closes without one."""
    session = session_factory()()
    try:
        yield session
    except BaseException:
        if session.in_transaction():
            await run_in_threadpool(_rollback_and_close, session)
        else:
            session.close()
        raise
    if session.in_transaction():
        await run_in_threadpool(_commit_and_close, session)
    else:
        session.close()


async def in_thread(
    session: Session, work: Callable[[Session], R], *, read_only: bool = False
) -> R:
    """`work(session)` and the commit, in one thread-pool hop, for an async route: a sync route
    costs FastAPI a hop for its body and another for checking its answer, and the session's end
    a third. The connection goes back to the pool with the commit.

    `read_only`: `work` reads in one statement, which is its own snapshot, so it runs without a
    transaction (autocommit) where the request has not begun one: no BEGIN and no COMMIT, two
    round trips of a GET's few. Sessions bound to a connection (the tests' rolled-back
    transaction) keep theirs."""

    def run() -> R:
        if read_only and not session.in_transaction() and isinstance(session.bind, Engine):
            session.connection(execution_options={"isolation_level": "AUTOCOMMIT"})
        result = work(session)
        with timing.phase("commit"):
            session.commit()
        return result

    return await run_in_threadpool(run)


def _commit_and_close(session: Session) -> None:
    try:
        with timing.phase("commit"):
            session.commit()
    finally:
        session.close()  # a failed commit: closing rolls the transaction back


def _rollback_and_close(session: Session) -> None:
    try:
        session.rollback()
    finally:
        session.close()


_ROOT = Path(__file__).resolve().parent.parent
