"""Refusals as 4xx responses whose message names the field and the limit."""

from __future__ import annotations

import logging
import re
from typing import Any, Sequence

from fastapi import HTTPException, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

log = logging.getLogger("cogrl")


def field_error(loc: Sequence[str | int], message: str, kind: str = "value_error") -> RequestValidationError:
    return RequestValidationError([{"type": kind, "loc": tuple(loc), "msg": message, "input": None}])


def from_pydantic(exc: Any, prefix: Sequence[str]) -> RequestValidationError:
    """A pydantic ValidationError raised below the request layer, located under `prefix`."""
    return RequestValidationError(
        [{"type": e["type"], "loc": (*prefix, *e["loc"]), "msg": e["msg"], "input": None} for e in exc.errors()]
    )


def _where(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    return ".".join(parts) or "body"


async def validation_handler(_: Request, exc: RequestValidationError) -> JSONResponse:
    errors = []
    for e in exc.errors():
        where = _where(e.get("loc", ()))
        errors.append({"loc": list(e.get("loc", ())), "field": where, "msg": e.get("msg", ""), "type": e.get("type", "")})
    message = "; ".join(f"{e['field']}: {e['msg']}" for e in errors)
    return JSONResponse(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, content={"detail": errors, "message": message})


def not_found(what: str, ident: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"{what} {ident} not found")


def conflict(message: str) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, message)


# The database went away, or every pooled connection is busy (overload): retry shortly.
TRANSIENT_DB_ERRORS = (OperationalError, InterfaceError, PoolTimeoutError)


def is_transient_db_error(exc: BaseException) -> bool:
    """A lost connection or a database that is restarting: worth retrying, not a bug."""
    return isinstance(exc, TRANSIENT_DB_ERRORS) or (isinstance(exc, DBAPIError) and bool(exc.connection_invalidated))


async def database_unavailable_handler(_: Request, exc: Exception) -> JSONResponse:
    """Registered for TRANSIENT_DB_ERRORS: the request failed because the database went away."""
    log.warning("database unavailable: %s: %s", type(exc).__name__, str(exc).splitlines()[0][:200])
    return JSONResponse(status_code=status.HTTP_503_SERVICE_UNAVAILABLE, headers={"Retry-After": "2"},
                        content={"detail": "the database is unavailable; try again shortly"})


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
NOT_FOUND = {404: _error("no such object, or not yours")}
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
    return JSONResponse({"detail": "Method Not Allowed"}, status_code=status.HTTP_405_METHOD_NOT_ALLOWED,
                        headers={"Allow": ", ".join(sorted(allowed))})
