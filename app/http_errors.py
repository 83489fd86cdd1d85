"""Every refused or failed API request answers one shape, RFC 9457's problem details
(`application/problem+json`): `type`, `title`, `status`, `detail` and `instance`, with `message`
kept beside `detail` (clients read it) and, for a 422, `errors` naming each field. Here is the
domain errors' one translation into HTTP (`domain_error_handler`, registered in app.main), the
handlers for validation, HTTP, database and unexpected errors, the bodies the schema documents,
and the schema's declaration of that media type on every route's errors (`problem_openapi`)."""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from http import HTTPStatus
from typing import Any

from fastapi import Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException

from app.errors import CogrlError, Conflict, Invalid, NotFound, QuotaExceeded, _where

PROBLEM_MEDIA_TYPE = "application/problem+json"
# The problem types cogrl defines (docs/guide.md, "Errors"); any other error is "about:blank",
# whose title is the status's own phrase.
PROBLEM_TYPES: dict[str, str] = {
    "invalid": "A field is out of bounds",
    "not-found": "No such object",
    "conflict": "The request clashes with the state",
    "quota-exceeded": "The key's compute quota is spent",
    "refused": "The request was refused",
    "database-unavailable": "The database is unavailable",
    "store-unavailable": "The artifact store is unavailable",
    "internal": "Internal server error",
}

log = logging.getLogger("cogrl")


def problem_body(
    status_code: int,
    detail: str,
    instance: str,
    kind: str | None = None,
    errors: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """An RFC 9457 problem: `kind` one of PROBLEM_TYPES, or None for a plain HTTP error."""
    body: dict[str, Any] = {
        "type": f"urn:cogrl:problem:{kind}" if kind else "about:blank",
        "title": PROBLEM_TYPES[kind] if kind else HTTPStatus(status_code).phrase,
        "status": status_code,
        "detail": detail,
        "instance": instance,
        # Kept from the shape before problem details, so that nothing that reads it breaks.
        "message": detail,
    }
    if errors is not None:
        body["errors"] = errors
    return body


def problem(
    request: Request,
    status_code: int,
    detail: str,
    kind: str | None = None,
    errors: list[dict[str, Any]] | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    return JSONResponse(
        problem_body(status_code, detail, request.url.path, kind, errors),
        status_code=status_code,
        headers=headers,
        media_type=PROBLEM_MEDIA_TYPE,
    )


# --- the domain errors' translation into HTTP answers ----------------------------------------

HTTP_STATUS: dict[type[CogrlError], tuple[int, str]] = {
    NotFound: (status.HTTP_404_NOT_FOUND, "not-found"),
    Conflict: (status.HTTP_409_CONFLICT, "conflict"),
    Invalid: (status.HTTP_422_UNPROCESSABLE_CONTENT, "invalid"),
    QuotaExceeded: (status.HTTP_429_TOO_MANY_REQUESTS, "quota-exceeded"),
}


def _kind(exc: CogrlError) -> tuple[int, str]:
    # A CogrlError of none of these kinds is a refusal the caller can fix: 400.
    return next(
        (found for cls, found in HTTP_STATUS.items() if isinstance(exc, cls)),
        (status.HTTP_400_BAD_REQUEST, "refused"),
    )


def http_status(exc: CogrlError) -> int:
    return _kind(exc)[0]


def as_validation_error(exc: Invalid) -> RequestValidationError:
    """The domain error located as a request names its fields: ("body", "budget", "env_steps")."""
    return RequestValidationError([{**e, "loc": (exc.part, *e["loc"])} for e in exc.errors()])


async def domain_error_handler(request: Request, exc: CogrlError) -> JSONResponse:
    """The API's answer to a domain error."""
    if isinstance(exc, Invalid):
        return await validation_handler(request, as_validation_error(exc))
    headers: dict[str, str] = {}
    if isinstance(exc, QuotaExceeded):
        # Named, so that clients tell it from the per-minute rate limit and do not retry it.
        headers["X-Cogrl-Quota"] = exc.quota
        if exc.retry_after is not None:
            headers["Retry-After"] = str(exc.retry_after)
    code, kind = _kind(exc)
    return problem(request, code, exc.message, kind, headers=headers or None)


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


async def validation_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = []
    for e in exc.errors():
        loc = _untagged(e.get("loc", ()))
        errors.append(
            {"loc": loc, "field": _where(loc), "msg": e.get("msg", ""), "type": e.get("type", "")}
        )
    message = "; ".join(f"{e['field']}: {e['msg']}" for e in errors)
    return problem(request, status.HTTP_422_UNPROCESSABLE_CONTENT, message, "invalid", errors)


async def http_error_handler(request: Request, exc: HTTPException) -> JSONResponse:
    """HTTPException (authentication, scopes, the rate limit, unknown paths) as a problem."""
    headers = dict(exc.headers) if exc.headers else None
    return problem(request, exc.status_code, str(exc.detail), headers=headers)


async def database_unavailable_handler(request: Request, exc: Exception) -> JSONResponse:
    """Registered for TRANSIENT_DB_ERRORS: the request failed because the database went away."""
    log.warning("database unavailable: %s: %s", type(exc).__name__, str(exc).splitlines()[0][:200])
    return problem(
        request,
        status.HTTP_503_SERVICE_UNAVAILABLE,
        "the database is unavailable; try again shortly",
        "database-unavailable",
        headers={"Retry-After": "2"},
    )


async def store_unavailable_handler(request: Request, exc: Exception) -> JSONResponse:
    """Registered for the artifact store's failures (app.artifacts.store.StoreError) other than
    an object gone or altered, which are bugs or losses and answer 500: S3 (or the disk) is
    away or refused, so a retry may land."""
    log.warning("artifact store unavailable: %s", str(exc).splitlines()[0][:300])
    return problem(
        request,
        status.HTTP_503_SERVICE_UNAVAILABLE,
        "the artifact store is unavailable; try again shortly",
        "store-unavailable",
        headers={"Retry-After": "2"},
    )


async def internal_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """What no other handler caught: a bug. Logged with its traceback; the caller learns no more
    than that it happened (nothing of the code or the data leaks into the answer)."""
    log.error(
        "unhandled %s on %s %s", type(exc).__name__, request.method, request.url.path, exc_info=exc
    )
    return problem(
        request,
        status.HTTP_500_INTERNAL_SERVER_ERROR,
        "an unexpected error; the server logged it",
        "internal",
    )


# --- what the schema documents ---------------------------------------------------------------


class Problem(BaseModel):
    """RFC 9457 problem details, the body of every error (media type application/problem+json)."""

    type: str = Field(description="urn:cogrl:problem:<kind> (docs/guide.md), or about:blank")
    title: str
    status: int
    detail: str = Field(description="what went wrong, naming the field or the limit")
    instance: str = Field(description="the request's path")
    message: str = Field(description="the same as detail (kept for clients of the older shape)")


class FieldError(BaseModel):
    loc: list[str | int]
    field: str = Field(description="the field's path, as `message` names it: budget.env_steps")
    msg: str
    type: str


class ValidationProblem(Problem):
    errors: list[FieldError] = Field(description="each field at fault")


class Pending(BaseModel):
    """Not an error: the answer is being made (see Retry-After)."""

    detail: str


def _error(description: str, model: type[BaseModel] = Problem) -> dict[str, Any]:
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
    422: _error("a field is out of bounds; `errors` names each and the limit", ValidationProblem),
}
QUERY_RESPONSES: dict[int | str, dict[str, Any]] = {422: BODY_RESPONSES[422]}


def problem_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    """The schema with every error response (4xx, 5xx) declared as application/problem+json, and
    FastAPI's own 422 body (HTTPValidationError) replaced by ValidationProblem: what the
    handlers above really answer."""
    components = schema.get("components", {}).get("schemas", {})
    for ops in schema.get("paths", {}).values():
        for op in ops.values():
            for code, response in op.get("responses", {}).items():
                if str(code)[0] not in "45" or "content" not in response:
                    continue
                content = response["content"]
                body = content.pop("application/json", None) or content.get(PROBLEM_MEDIA_TYPE)
                if body is None:
                    continue
                if body.get("schema", {}).get("$ref", "").endswith("/HTTPValidationError"):
                    body = {"schema": {"$ref": "#/components/schemas/ValidationProblem"}}
                content[PROBLEM_MEDIA_TYPE] = body
    for name in ("HTTPValidationError", "ValidationError"):  # no longer referenced
        components.pop(name, None)
    return schema


async def method_not_allowed_handler(request: Request, exc: Exception) -> JSONResponse:
    """405 whose Allow lists every method of the path. Starlette's names only the first route
    that matched the path, and GET and POST of one path are two routes here."""
    allowed = set()
    for template, ops in request.app.openapi()["paths"].items():
        if re.fullmatch(re.sub(r"\\{[^/]+\\}", "[^/]+", re.escape(template)), request.url.path):
            allowed |= {m.upper() for m in ops}
    if "GET" in allowed:
        allowed.add("HEAD")
    return problem(
        request,
        status.HTTP_405_METHOD_NOT_ALLOWED,
        "Method Not Allowed",
        headers={"Allow": ", ".join(sorted(allowed))},
    )
