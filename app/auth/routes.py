"""Logging in with a key: the dashboard trades a key for an HttpOnly session cookie."""

from __future__ import annotations

from datetime import UTC, datetime

from fastapi import APIRouter, HTTPException, Request, Response
from fastapi import status as http
from pydantic import BaseModel, Field

from app.auth import keys
from app.auth.ratelimit import check_rate
from app.auth.service import SESSION_COOKIE, Reader, session_token, unauthorized
from app.deps import SessionDep, SettingsDep
from app.http_errors import AUTH_RESPONSES, BODY_RESPONSES
from app.routing import JsonRoute
from app.validation import Strict

router = APIRouter(prefix="/v1/session", tags=["session"], route_class=JsonRoute)


class LoginIn(Strict):
    key: str = Field(
        min_length=1, max_length=keys.MAX_KEY_LEN, description="an API key from `cogrl keys create`"
    )


class SessionOut(BaseModel):
    key_id: str | None
    scope: str
    expires_at: datetime | None = None


@router.post(
    "",
    response_model=SessionOut,
    operation_id="create_session",
    responses={**AUTH_RESPONSES, **BODY_RESPONSES},
)
def create_session(
    body: LoginIn,
    session: SessionDep,
    settings: SettingsDep,
    response: Response,
    request: Request,
) -> SessionOut:
    """Log in: check the key and set the session cookie (HttpOnly, Secure, SameSite=Strict)."""
    # A budget per client address: one shared by everyone let any client block every login. A
    # key is 256 random bits, so spreading guesses over many addresses gains an attacker nothing.
    client = request.client.host if request.client else "unknown"
    retry_after = check_rate(f"login:{client}", settings)
    if retry_after is not None:
        raise HTTPException(
            http.HTTP_429_TOO_MANY_REQUESTS,
            "too many logins; try again later",
            headers={"Retry-After": str(retry_after)},
        )
    row = keys.authenticate(session, body.key)
    if row is None:
        raise unauthorized("this API key is not valid (unknown, malformed or revoked)")
    token, expires = session_token(settings, row)
    response.set_cookie(
        SESSION_COOKIE,
        token,
        max_age=settings.session_max_age_s,
        httponly=True,
        secure=True,
        samesite="strict",
        path="/",
    )
    return SessionOut(
        key_id=row.id, scope=row.scope, expires_at=datetime.fromtimestamp(expires, UTC)
    )


@router.get("", response_model=SessionOut, operation_id="get_session", responses=AUTH_RESPONSES)
def get_session(principal: Reader) -> SessionOut:
    """Who the request is: the key's id and scope (the open local admin has no id)."""
    return SessionOut(key_id=principal.key_id, scope=principal.scope)


@router.delete("", status_code=http.HTTP_204_NO_CONTENT, operation_id="delete_session")
def delete_session(response: Response) -> Response:
    """Log out: drop the session cookie."""
    response = Response(status_code=http.HTTP_204_NO_CONTENT)
    response.delete_cookie(SESSION_COOKIE, path="/", secure=True, httponly=True, samesite="strict")
    return response
