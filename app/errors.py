"""Refusals: the services' domain errors, and their one translation into 4xx responses whose
message names the field and the limit.

Services (app.jobs, app.library, app.scenarios.service, app.policies.inference, app.jobs.idempotency) raise only the
CogrlError family below and never an HTTP exception, so the same code can run in a Celery worker,
where an HTTP type means nothing. The API turns them into its answers here, once
(`domain_error_handler`, registered in app.main); the dashboard renders them as pages.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

log = logging.getLogger("cogrl")


# --- the domain errors -----------------------------------------------------------------------


def _where(loc: Sequence[Any]) -> str:
    """A field's path as a message names it: budget.env_steps (without a request's part)."""
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    return ".".join(parts) or "body"


class CogrlError(Exception):
    """Base of every refusal a service raises; `message` is what the caller is told."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class NotFound(CogrlError):
    """No such object, or not the caller's: another user's object is as absent as a missing one."""

    def __init__(self, what: str, ident: str) -> None:
        super().__init__(f"{what} {ident} not found")


class Conflict(CogrlError):
    """The request is valid but clashes with the state (a reused key, a case already in that state)."""


class QuotaExceeded(CogrlError):
    """The caller's key holds its share of the service's compute already (app.jobs.quotas)."""

    def __init__(self, quota: str, message: str, retry_after: int | None = None) -> None:
        super().__init__(message)
        self.quota, self.retry_after = quota, retry_after


class Invalid(CogrlError):
    """Fields the input got wrong, each with its `loc` (the field's path in the service's input:
    ("budget", "env_steps")), `msg` and `type`, as pydantic names them. `part` says where a
    request carries those fields ("body", "query", "header"); only the HTTP edge puts it in front
    of the path (app.http_errors), so that the services do not know they serve HTTP."""

    def __init__(self, problems: Sequence[dict[str, Any]], part: str = "body") -> None:
        self.part = part
        self._errors = [
            {"type": p["type"], "loc": tuple(p["loc"]), "msg": p["msg"], "input": None}
            for p in problems
        ]
        super().__init__("; ".join(f"{_where(p['loc'])}: {p['msg']}" for p in self._errors))

    def errors(self) -> list[dict[str, Any]]:
        """As pydantic's validation errors name it, so code reading either reads this."""
        return list(self._errors)


class InvalidField(Invalid):
    """One field out of bounds, located by its path in the input: ("budget", "env_steps")."""

    def __init__(
        self,
        loc: Sequence[str | int],
        message: str,
        kind: str = "value_error",
        part: str = "body",
    ) -> None:
        super().__init__([{"type": kind, "loc": loc, "msg": message}], part)


def from_pydantic(exc: Any, prefix: Sequence[str] = ()) -> Invalid:
    """A pydantic ValidationError raised below the request layer, located under `prefix`."""
    return Invalid(
        [{"type": e["type"], "loc": (*prefix, *e["loc"]), "msg": e["msg"]} for e in exc.errors()]
    )


# The database went away, or every pooled connection is busy (overload): retry shortly.
TRANSIENT_DB_ERRORS = (OperationalError, InterfaceError, PoolTimeoutError)
