"""The domain errors' one translation into HTTP: 4xx responses whose message names the field
and the limit (`domain_error_handler`, registered in app.main), the validation handler, and the
error bodies the schema documents."""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from typing import Any

from fastapi import Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from app.errors import CogrlError, Conflict, Invalid, NotFound, QuotaExceeded, _where

# --- their translation into HTTP answers -----------------------------------------------------

# Invalid is a 422 in the shape of FastAPI's own validation errors (validation_handler).
HTTP_STATUS: dict[type[CogrlError], int] = {
    NotFound: status.HTTP_404_NOT_FOUND,
    Conflict: status.HTTP_409_CONFLICT,
    Invalid: status.HTTP_422_UNPROCESSABLE_CONTENT,
    QuotaExceeded: status.HTTP_429_TOO_MANY_REQUESTS,
}

log = logging.getLogger("cogrl")


def http_status(exc: CogrlError) -> int:
    # A CogrlError of none of these kinds is a refusal the caller can fix: 400.
    return next(
        (code for cls, code in HTTP_STATUS.items() if isinstance(exc, cls)),
        status.HTTP_400_BAD_REQUEST,
    )


def as_validation_error(exc: Invalid) -> RequestValidationError:
    """The domain error located as a request names its fields: ("body", "budget", "env_steps")."""
    return RequestValidationError([{**e, "loc": (exc.part, *e["loc"])} for e in exc.errors()])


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
