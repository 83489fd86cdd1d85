"""Refusals: the services' domain errors, and their one translation into 4xx responses whose
message names the field and the limit.

Services (app.jobs, app.cognition, app.specs, app.inference, app.idempotency) raise only the
CogrlError family below and never an HTTP exception, so the same code can run in a Celery worker,
where an HTTP type means nothing. The API turns them into its answers here, once
(`domain_error_handler`, registered in app.main); the dashboard renders them as pages.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from typing import Any

from fastapi import Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

log = logging.getLogger("cogrl")


# --- the domain errors -----------------------------------------------------------------------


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
    """The caller's key holds its share of the service's compute already (app.quotas)."""

    def __init__(self, quota: str, message: str, retry_after: int | None = None) -> None:
        super().__init__(message)
        self.quota, self.retry_after = quota, retry_after


class Invalid(CogrlError):
    """Fields the request got wrong, each with the `loc`, `msg` and `type` that a 422 lists."""

    def __init__(self, problems: Sequence[dict[str, Any]]) -> None:
        self._errors = [
            {"type": p["type"], "loc": tuple(p["loc"]), "msg": p["msg"], "input": None}
            for p in problems
        ]
        super().__init__("; ".join(f"{_where(p['loc'])}: {p['msg']}" for p in self._errors))

    def errors(self) -> list[dict[str, Any]]:
        """As pydantic's and FastAPI's validation errors name it, so code reading either reads this."""
        return list(self._errors)


class InvalidField(Invalid):
    """One field out of bounds, located as a request names it: ("body", "budget", "env_steps")."""

    def __init__(self, loc: Sequence[str | int], message: str, kind: str = "value_error") -> None:
        super().__init__([{"type": kind, "loc": loc, "msg": message}])


def from_pydantic(exc: Any, prefix: Sequence[str]) -> Invalid:
    """A pydantic ValidationError raised below the request layer, located under `prefix`."""
    return Invalid(
        [{"type": e["type"], "loc": (*prefix, *e["loc"]), "msg": e["msg"]} for e in exc.errors()]
    )


# --- their translation into HTTP answers -----------------------------------------------------

# Invalid is a 422 in the shape of FastAPI's own validation errors (validation_handler).
HTTP_STATUS: dict[type[CogrlError], int] = {
    NotFound: status.HTTP_404_NOT_FOUND,
    Conflict: status.HTTP_409_CONFLICT,
    Invalid: status.HTTP_422_UNPROCESSABLE_CONTENT,
    QuotaExceeded: status.HTTP_429_TOO_MANY_REQUESTS,
}


def http_status(exc: CogrlError) -> int:
    # A CogrlError of none of these kinds is a refusal the caller can fix: 400.
    return next(
        (code for cls, code in HTTP_STATUS.items() if isinstance(exc, cls)),
        status.HTTP_400_BAD_REQUEST,
    )


def as_validation_error(exc: Invalid) -> RequestValidationError:
    return RequestValidationError(exc.errors())


async def domain_error_handler(request: Request, exc: CogrlError) -> JSONResponse:
    """The API's answer to a domain error: the JSON that HTTPException or a validation error gave."""
    if isinstance(exc, Invalid):
        return await validation_handler(request, as_validation_error(exc))
    headers: dict[str, str] = {}
    if isinstance(exc, QuotaExceeded):
        # Named, so that clients tell it from the per-minute rate limit and do not retry it.
        headers["X-Cogrl-Quota"] = exc.quota
        if exc.retry_after is not None:
            headers["Retry-After"] = str(exc.retry_after)
    return JSONResponse(
        status_code=http_status(exc), content={"detail": exc.message}, headers=headers or None
    )


def _where(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    return ".".join(parts) or "body"


# The tags of the body's tagged unions (schemas.WarmStartIn, schemas.TargetField): pydantic puts
# the tag in an error's loc, but a client names the field as it sent it (target.success_rate).
UNION_TAGS = {"warm_start": ("mode", "policy"), "target": ("rule", "off")}


def _untagged(loc: Sequence[Any]) -> list[Any]:
    """The loc without the tag that follows a body's union field (only there: one level down).
    warm_start's "policy" tag is also its field's name: body.warm_start.policy is the field (as
    control names it), body.warm_start.policy.policy the tag, then the field."""
    parts = list(loc)
    if len(parts) > 2 and parts[0] == "body" and parts[2] in UNION_TAGS.get(str(parts[1]), ()):
        if parts[2] != "policy" or len(parts) > 3:
            del parts[2]
    return parts


async def validation_handler(_: Request, exc: RequestValidationError) -> JSONResponse:
    errors = []
    for e in exc.errors():
        loc = _untagged(e.get("loc", ()))
        where = _where(loc)
        errors.append(
            {
                "loc": loc,
                "field": where,
                "msg": e.get("msg", ""),
                "type": e.get("type", ""),
            }
        )
    message = "; ".join(f"{e['field']}: {e['msg']}" for e in errors)
    return JSONResponse(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        content={"detail": errors, "message": message},
    )


# The database went away, or every pooled connection is busy (overload): retry shortly.
TRANSIENT_DB_ERRORS = (OperationalError, InterfaceError, PoolTimeoutError)


def is_transient_db_error(exc: BaseException) -> bool:
    """A lost connection or a database that is restarting: worth retrying, not a bug."""
    return isinstance(exc, TRANSIENT_DB_ERRORS) or (
        isinstance(exc, DBAPIError) and bool(exc.connection_invalidated)
    )


async def database_unavailable_handler(_: Request, exc: Exception) -> JSONResponse:
    """Registered for TRANSIENT_DB_ERRORS: the request failed because the database went away."""
    log.warning("database unavailable: %s: %s", type(exc).__name__, str(exc).splitlines()[0][:200])
    return JSONResponse(
        status_code=status.HTTP_503_SERVICE_UNAVAILABLE,
        headers={"Retry-After": "2"},
        content={"detail": "the database is unavailable; try again shortly"},
    )


class ErrorOut(BaseModel):
    detail: str


class ValidationErrorOut(BaseModel):
    detail: list[dict[str, Any]]
    message: str


def _error(description: str, model: type[BaseModel] = ErrorOut) -> dict[str, Any]:
    return {"model": model, "description": description}


# Every refusal a route can answer with, so the OpenAPI schema (and schemathesis) know them.
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: _error("no valid API key or session"),
    403: _error("the key lacks the scope"),
    429: _error("rate limit reached; see Retry-After"),
    503: _error("the database is unavailable; see Retry-After"),
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: _error("no such object, or not yours")}
BODY_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: _error("the body is not JSON"),
    413: _error("request body too large"),
    422: _error("a field is out of bounds; `message` names it and the limit", ValidationErrorOut),
}
QUERY_RESPONSES: dict[int | str, dict[str, Any]] = {422: BODY_RESPONSES[422]}


async def method_not_allowed_handler(request: Request, exc: Exception) -> JSONResponse:
    """405 whose Allow lists every method of the path. Starlette's names only the first route
    that matched the path, and GET and POST of one path are two routes here."""
    allowed = set()
    for template, ops in request.app.openapi()["paths"].items():
        if re.fullmatch(re.sub(r"\\{[^/]+\\}", "[^/]+", re.escape(template)), request.url.path):
            allowed |= {m.upper() for m in ops}
    if "GET" in allowed:
        allowed.add("HEAD")
    return JSONResponse(
        {"detail": "Method Not Allowed"},
        status_code=status.HTTP_405_METHOD_NOT_ALLOWED,
        headers={"Allow": ", ".join(sorted(allowed))},
    )
