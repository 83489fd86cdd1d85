"""Liveness and readiness."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy import text

from app import queue
from app.auth.service import Reader
from app.db import get_engine
from app.http_errors import AUTH_RESPONSES

router = APIRouter(tags=["health"])


class HealthOut(BaseModel):
    status: str


class ReadyOut(BaseModel):
    status: Literal["ready", "unavailable"]
    database: bool
    broker: bool


@router.get("/healthz", response_model=HealthOut, operation_id="healthz")
def healthz() -> dict:
    """The process answers."""
    return {"status": "ok"}


# The answer is a JSONResponse (so 503 when not ready): the model only documents its body.
@router.get("/readyz", response_model=ReadyOut, operation_id="readyz", responses=AUTH_RESPONSES)
def readyz(_: Reader) -> JSONResponse:
    """The database and the broker are reachable."""
    checks = {"database": False, "broker": False}
    try:
        with get_engine().connect() as conn:
            conn.execute(text("SELECT 1"))
        checks["database"] = True
    except Exception:
        pass
    checks["broker"] = queue.broker_reachable()
    ready = all(checks.values())
    return JSONResponse(
        {"status": "ready" if ready else "unavailable", **checks}, status_code=200 if ready else 503
    )
