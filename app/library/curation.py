"""Curating the library: quarantine and restore with an audit trail (the export and import
between deployments are app.library.exchange)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import utcnow
from app.errors import Conflict
from app.library.service import bump
from app.models import (
    Case,
    CaseEvent,
)


def set_status(session: Session, case: Case, *, status: str, actor: str, reason: str) -> CaseEvent:
    """Quarantine ('quarantined') or restore ('active') a case, recorded in its audit trail."""
    if case.status == status:
        raise Conflict(f"case {case.id} is already {status}")
    case.status, case.updated_at = status, utcnow()
    event = CaseEvent(
        case_id=case.id,
        action="quarantine" if status == "quarantined" else "restore",
        actor=actor,
        reason=reason,
    )
    session.add(event)
    bump(session, [case.id])
    session.flush()
    return event


def events(session: Session, case_id: str) -> list[CaseEvent]:
    return list(
        session.scalars(
            select(CaseEvent)
            .where(CaseEvent.case_id == case_id)
            .order_by(CaseEvent.created_at, CaseEvent.id)
        )
    )
