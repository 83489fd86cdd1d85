"""Listings and their pagination, shared by every domain: a bounded offset or an opaque keyset
cursor, and counts capped so a page never scans the whole table."""

from __future__ import annotations

import base64
import json
import re
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Generic, TypeVar

from pydantic import (
    BaseModel,
    Field,
)
from sqlalchemy import Select, and_, func, or_, select
from sqlalchemy.orm import InstrumentedAttribute, Session

from app.errors import InvalidField

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """One page of a listing (app.pagination.paginate)."""

    items: list[T]
    total: int = Field(
        description="rows over all pages, counted up to 10,000 (total_exact says if there are more)"
    )
    total_exact: bool = Field(True, description="false when more rows exist than `total`")
    limit: int
    offset: int
    next: str | None = Field(
        None, description="pass as `cursor` for the page after this one; null on the last page"
    )

    @classmethod
    def of(cls, listing: Listing[Any], items: list[T], limit: int, offset: int) -> Page[T]:
        """The answer for a page of app.pagination (a Listing) whose rows became `items`."""
        return cls(
            items=items,
            total=listing.total,
            total_exact=listing.total_exact,
            limit=limit,
            offset=offset,
            next=listing.next,
        )


class Items(BaseModel, Generic[T]):
    """A listing short enough to answer whole."""

    items: list[T]


# --- pagination --------------------------------------------------------------------------------

# OFFSET reads and drops every row it skips, so a deep offset costs a scan of the table; a listing
# skips at most this many rows by offset, and further pages go by cursor, which seeks instead.
MAX_OFFSET = 10_000
# A listing's `total` is counted up to this many rows, so the count never reads a whole table.
MAX_TOTAL = 10_000
_ID = re.compile(r"[0-9a-f]{1,64}")


@dataclass(frozen=True)
class Keyset:
    """A listing's order, a timestamp then the id (each ascending or descending): the page after a
    row starts where that row's key is, found through the index instead of by skipping rows."""

    time: InstrumentedAttribute[datetime]
    id: InstrumentedAttribute[str]
    time_desc: bool = True
    id_desc: bool = False

    def order(self) -> list[Any]:
        return [
            self.time.desc() if self.time_desc else self.time.asc(),
            self.id.desc() if self.id_desc else self.id.asc(),
        ]

    def cursor_of(self, row: Any) -> str:
        key = [getattr(row, self.time.key).isoformat(), getattr(row, self.id.key)]
        return base64.urlsafe_b64encode(json.dumps(key).encode()).decode().rstrip("=")

    def after(self, cursor: str) -> Any:
        """Rows after the cursor's row in this order; Invalid naming `cursor` for one we never gave."""
        try:
            raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
            stamp, key = json.loads(raw)
            when = datetime.fromisoformat(stamp)
            # Ids are hex (models.new_id); anything else (a NUL byte, say) never reaches SQL.
            if not isinstance(key, str) or not _ID.fullmatch(key) or when.tzinfo is None:
                raise ValueError(key)
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            raise InvalidField(
                ("cursor",), "not a cursor: pass a page's `next` as it came", part="query"
            ) from exc
        time_beyond = self.time < when if self.time_desc else self.time > when
        id_beyond = self.id < key if self.id_desc else self.id > key
        # The first term is a plain range, so the index on the timestamp serves the seek.
        edge = self.time <= when if self.time_desc else self.time >= when
        return and_(edge, or_(time_beyond, and_(self.time == when, id_beyond)))


@dataclass(frozen=True)
class Listing(Generic[T]):
    """One page of a listing: its rows, the rows over all pages (counted up to MAX_TOTAL) and the
    cursor of the next page (None on the last)."""

    items: list[T]
    total: int
    total_exact: bool
    next: str | None


def count_upto(session: Session, query: Select[Any], cap: int = MAX_TOTAL) -> tuple[int, bool]:
    """The rows of a query up to `cap`, and whether that is all of them: the count stops reading
    at cap + 1 rows."""
    capped = query.order_by(None).limit(cap + 1).subquery()
    n = session.scalar(select(func.count()).select_from(capped)) or 0
    return min(n, cap), n <= cap


def paginate(
    session: Session,
    query: Select[Any],
    keyset: Keyset,
    limit: int,
    offset: int = 0,
    cursor: str | None = None,
) -> Listing[Any]:
    """One page of a query in `keyset`'s order: after `cursor` when given, then `offset` rows
    skipped; the API's limit, offset and cursor, and the dashboard's page numbers (page_offset)."""
    if offset > MAX_OFFSET:
        raise InvalidField(
            ("offset",), f"at most {MAX_OFFSET}: page further with `cursor`", part="query"
        )
    total, exact = count_upto(session, query)
    if cursor is not None:
        query = query.where(keyset.after(cursor))
    rows = list(
        session.scalars(query.order_by(*keyset.order()).limit(limit + 1).offset(offset)).all()
    )
    more = len(rows) > limit
    rows = rows[:limit]
    return Listing(rows, total, exact, keyset.cursor_of(rows[-1]) if more else None)


def page_offset(page: int, per_page: int, name: str = "page") -> int:
    """The offset of a dashboard page (numbered from 1); Invalid naming the page's query
    parameter (`name`) past MAX_OFFSET."""
    offset = (page - 1) * per_page
    if offset > MAX_OFFSET:
        raise InvalidField(
            (name,),
            f"page {page} at {per_page} per page skips {offset:,} rows; at most {MAX_OFFSET:,} "
            "(filter the list, or page through the API's cursor)",
            part="query",
        )
    return offset


def page_count(total: int, per_page: int) -> int:
    """Pages a listing fills that page numbers reach; an empty one still shows one page."""
    return max(1, min(-(-total // per_page), MAX_OFFSET // per_page + 1))
