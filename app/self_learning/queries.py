"""Reads of self-learning cycles that the API and the dashboard share."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.models import (
    Cycle,
    CycleStatus,
)
from app.pagination import Keyset, Listing, paginate

# --- self-learning -----------------------------------------------------------------------------


CYCLES = Keyset(Cycle.created_at, Cycle.id, time_desc=True, id_desc=False)


def list_cycles(
    session: Session, limit: int, offset: int, cursor: str | None = None
) -> Listing[Cycle]:
    """Self-learning cycles, newest first."""
    return paginate(session, select(Cycle), CYCLES, limit, offset, cursor)


def any_cycle_running(session: Session) -> bool:
    return (
        session.scalar(select(Cycle.id).where(Cycle.status == CycleStatus.RUNNING).limit(1))
        is not None
    )
