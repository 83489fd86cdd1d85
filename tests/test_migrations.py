"""Migrations upgrade from empty and downgrade again, on SQLite and on PostgreSQL."""

from __future__ import annotations

import uuid

from alembic import command
from sqlalchemy import create_engine, inspect

from app.migrate import alembic_config
from tests.conftest import create_database, drop_database

TABLES = {
    "specs",
    "algorithms",
    "cases",
    "case_results",
    "jobs",
    "runs",
    "artifacts",
    "policies",
    "case_events",
    "library_state",
    "cycles",
    "cycle_candidates",
    "api_keys",
    "schedule_ticks",
    "idempotency_keys",
    "library_changes",
    "policy_names",
    "policy_tags",
}


def _roundtrip(url: str) -> None:
    cfg = alembic_config(url)
    command.upgrade(cfg, "head")
    engine = create_engine(url)
    assert TABLES <= set(inspect(engine).get_table_names())
    command.check(cfg)  # the models and the migrations agree
    command.downgrade(cfg, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    command.upgrade(cfg, "head")
    engine.dispose()


def test_sqlite_roundtrip(tmp_path) -> None:
    _roundtrip(f"sqlite:///{tmp_path / 'm.sqlite3'}")


def test_postgres_roundtrip() -> None:
    name = f"cogrl_mig_{uuid.uuid4().hex[:8]}"
    url = create_database(name)
    try:
        _roundtrip(url)
    finally:
        drop_database(name)
