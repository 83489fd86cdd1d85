"""Refusals as 4xx responses whose message names the field and the limit."""

from __future__ import annotations

from typing import Any, Sequence

from fastapi import HTTPException, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse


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
