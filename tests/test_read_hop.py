"""app.db.in_thread: a route's work and its commit in one thread hop, and a read-only one
without a transaction, on a session bound to the engine as the API's are (real PostgreSQL)."""

from __future__ import annotations

import asyncio
from typing import Any

import psycopg
import pytest
from sqlalchemy import select, text
from sqlalchemy.orm import Session

from app.db import engine_for, in_thread
from app.models import Job


def transaction_status(session: Session) -> psycopg.pq.TransactionStatus:
    raw = session.connection().connection.dbapi_connection
    assert isinstance(raw, psycopg.Connection)
    return raw.info.transaction_status


@pytest.mark.parametrize("read_only", [True, False])
def test_a_read_only_hop_opens_no_transaction(database: str, read_only: bool) -> None:
    session = Session(engine_for(database))
    try:

        def work(s: Session) -> tuple[Any, psycopg.pq.TransactionStatus]:
            return s.scalar(select(Job.id).limit(1)), transaction_status(s)

        _, status = asyncio.run(in_thread(session, work, read_only=read_only))
        # Autocommit: the SELECT ran outside BEGIN ... COMMIT; else inside the request's own.
        TS = psycopg.pq.TransactionStatus
        assert status == (TS.IDLE if read_only else TS.INTRANS)
        assert not session.in_transaction()  # committed, and the connection went back
    finally:
        session.close()


def test_a_request_that_began_a_transaction_keeps_it(database: str) -> None:
    """The key's check on a cache miss reads (and may stamp the key) first: the read-only hop
    then goes on inside that transaction and commits it."""
    session = Session(engine_for(database))
    try:
        session.execute(text("SELECT 1"))
        status = asyncio.run(in_thread(session, transaction_status, read_only=True))
        assert status == psycopg.pq.TransactionStatus.INTRANS
        assert not session.in_transaction()
    finally:
        session.close()
