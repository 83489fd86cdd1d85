"""Mirror the in-code registry (A, Lambda) into the algorithms table, so SQL can join on it."""

from __future__ import annotations

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from app.db import utcnow
from app.models import Algorithm
from learn import registry


def sync_algorithms(engine: Engine) -> None:
    with Session(engine) as session, session.begin():
        for entry in registry.ALGORITHMS.values():
            row = session.get(Algorithm, entry.name) or Algorithm(name=entry.name)
            row.title, row.version, row.description = entry.title, entry.version, entry.description
            row.space, row.defaults, row.updated_at = entry.space(), entry.defaults(), utcnow()
            session.add(row)
