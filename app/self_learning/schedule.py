"""Each tick of a beat schedule runs once: not twice under two beats, not skipped after a restart.

Beat only says "now"; the database says which tick that is. A tick is `slot = floor(epoch
seconds / every_s)`, and `claim_ticks` inserts one row per (schedule name, slot) under the
primary key, so of any number of callers (two beats, a duplicated message, a restarted beat
that fires at once) exactly one gets each slot. Slots passed while no beat ran (a restart, an
outage) are claimed by the next call, up to `catch_up` (100) of them, so none is missed.

Use it in any beat-scheduled task:

    with session_factory()() as session:
        for slot in claim_ticks(session, "self_learning", every_s=3600):
            run_cycle(session, slot)        # one cycle per tick, whatever beat did

The reaper (worker/tasks.py) runs through it; so should the self-learning cycle.
"""

from __future__ import annotations

import math
import time

from sqlalchemy import func, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Session

from app.db import utcnow
from app.models import ScheduleTick


def current_slot(every_s: float, now: float | None = None) -> int:
    return math.floor((time.time() if now is None else now) / every_s)


def claim_ticks(
    session: Session,
    name: str,
    every_s: float,
    *,
    claimed_by: str = "",
    catch_up: int = 100,
    now: float | None = None,
) -> list[int]:
    """Claim the slots of schedule `name` due by now that nobody has claimed, and commit.

    Returns the slots this caller won, oldest first: empty when another caller already has the
    current one. The first call ever claims just the current slot (nothing before it was due). One
    INSERT ... ON CONFLICT DO NOTHING RETURNING: of two callers racing, each slot goes to one.
    """
    slot = current_slot(every_s, now)
    last = session.scalar(select(func.max(ScheduleTick.slot)).where(ScheduleTick.name == name))
    first = slot if last is None else max(last + 1, slot - catch_up + 1)
    if first > slot:
        return []
    insert = pg_insert if session.get_bind().dialect.name == "postgresql" else sqlite_insert
    rows = [
        {"name": name, "slot": s, "claimed_by": claimed_by[:255], "claimed_at": utcnow()}
        for s in range(first, slot + 1)
    ]
    stmt = insert(ScheduleTick).values(rows).on_conflict_do_nothing().returning(ScheduleTick.slot)
    won = sorted(session.scalars(stmt))
    session.commit()
    return won
