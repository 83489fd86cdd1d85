"""Who is calling, and what they may do.

Every route but /healthz depends on `Reader`, `Submitter` or `Admin`. A caller is an API key sent
as `Authorization: Bearer cgrl_...`, or the signed session cookie `POST /v1/session` sets for the
dashboard. With COGRL_AUTH=open (the embedded default, loopback only) a request without a key is
the local admin; a key that is sent is still checked, so ownership can be tried locally.
Missing or bad credentials answer 401, a missing scope 403; each authenticated request also
passes the per-key rate limit (429); the open local principal is not limited.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from datetime import timedelta
from typing import Annotated
from urllib.parse import urlsplit

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from app.auth import keys
from app.auth.ratelimit import visit_key
from app.db import utcnow
from app.deps import SessionDep
from app.models import ApiKey
from app.settings import Settings, get_settings, is_loopback

SCOPES = keys.SCOPES
# A scope implies the ones before it.
_IMPLIES = {"read": {"read"}, "submit": {"read", "submit"}, "admin": {"read", "submit", "admin"}}
SESSION_COOKIE = "cogrl_session"
CSRF_HEADER = "X-Cogrl-Csrf"
_SAFE_METHODS = ("GET", "HEAD", "OPTIONS")

bearer = HTTPBearer(
    auto_error=False,
    scheme_name="api_key",
    bearerFormat="cgrl_<id>_<secret>",
    description="An API key from `cogrl keys create`; or the session cookie POST /v1/session sets",
)


@dataclass(frozen=True)
class Principal:
    key_id: str | None  # None: the open local principal
    scope: str

    def can(self, scope: str) -> bool:
        return scope in _IMPLIES[self.scope]

    @property
    def is_admin(self) -> bool:
        return self.scope == "admin"

    @property
    def owner(self) -> str | None:
        """The owner recorded on jobs; admins and the open principal see every job."""
        return None if self.is_admin else self.key_id

    def owns(self, owner: str | None) -> bool:
        return self.is_admin or owner == self.key_id


OPEN = Principal(key_id=None, scope="admin")


def unauthorized(message: str) -> HTTPException:
    return HTTPException(
        status.HTTP_401_UNAUTHORIZED, message, headers={"WWW-Authenticate": "Bearer"}
    )


# --- the session cookie: key id, expiry, and a MAC over both and the key's hash -------------


def _mac(settings: Settings, key_id: str, expires: int, key_hash: str) -> str:
    msg = f"{key_id}.{expires}.{key_hash}".encode()
    return hmac.new(
        settings.secret_key.get_secret_value().encode(), msg, hashlib.sha256
    ).hexdigest()


def session_token(settings: Settings, row: ApiKey) -> tuple[str, int]:
    expires = int(time.time()) + settings.session_max_age_s
    return f"{row.id}.{expires}.{_mac(settings, row.id, expires, row.hash)}", expires


def _from_session(session: Session, settings: Settings, token: str) -> ApiKey | None:
    parts = token.split(".")
    # isascii: "²".isdigit() is True, and int() refuses it (a 500 without a key, before).
    stamp = parts[1] if len(parts) == 3 else ""
    if len(token) > 200 or not (stamp.isascii() and stamp.isdigit()) or int(stamp) < time.time():
        return None
    row = keys.find_live_key(session, parts[0])
    if row is None or not hmac.compare_digest(
        parts[2], _mac(settings, row.id, int(parts[1]), row.hash)
    ):
        return None
    return row


def _same_origin(request: Request) -> bool:
    origin = request.headers.get("origin")
    return origin is not None and origin == f"{request.url.scheme}://{request.url.netloc}"


def _client_is_local(request: Request) -> bool:
    host = request.client.host if request.client else ""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_of(netloc: str) -> str | None:
    """The host name of a `Host` header or an origin's authority, without port or brackets."""
    try:
        return urlsplit(f"//{netloc}").hostname
    except ValueError:
        return None


def _check_open_request(request: Request, settings: Settings) -> None:
    """Open mode serves whoever is on this machine, browsers included: a page elsewhere must not
    use the user's browser against it. A `Host` that is not one of ours is DNS rebinding (a
    hostile name resolved to 127.0.0.1), refused for every request; a write whose `Origin` (or
    Fetch metadata) says it came from another site is a cross-site request, refused. A terminal's
    curl sends neither header, and goes on working as before."""
    host_header = request.headers.get("host", "")
    host = host_of(host_header)
    if host is None or not (
        is_loopback(host) or host in {h.lower() for h in settings.allowed_hosts}
    ):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"Host {host_header[:100]!r} is not a name this open server answers to "
            "(127.0.0.1, localhost, ::1 or COGRL_ALLOWED_HOSTS)",
        )
    if request.method in _SAFE_METHODS:
        return
    origin = request.headers.get("origin")
    if origin is not None and not _same_origin(request):
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            f"a write from another origin ({origin[:100]!r}) is refused: this server runs open, "
            "for its own pages and local clients only",
        )
    if request.headers.get("sec-fetch-site") == "cross-site":
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "a cross-site write is refused: this server runs open, for its own pages and local "
            "clients only",
        )


def _verify_key(session: Session, key: str) -> keys.Verified | None:
    """The key checked against the database (and remembered for COGRL_KEY_CACHE_S), or None."""
    row = keys.authenticate(session, key)
    if row is None:
        return None
    _stamp_use(row)
    return keys.VERIFIED.put(key, row)


def _stamp_use(row: ApiKey) -> None:
    if row.last_used_at is None or utcnow() - row.last_used_at > timedelta(minutes=1):
        row.last_used_at = utcnow()  # at most one write a minute per key


def _from_cookie(session: Session, settings: Settings, token: str) -> ApiKey | None:
    row = _from_session(session, settings, token)
    if row is not None:
        _stamp_use(row)
    return row


async def current_principal(
    request: Request,
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Principal:
    """Async, on the event loop: a key verified in the last COGRL_KEY_CACHE_S costs no query and
    no thread hop, only the rate limiter's round trip; the database is read in the thread pool."""
    settings = get_settings()
    if credentials is not None:
        key = credentials.credentials
        verified = keys.VERIFIED.get(key, settings.key_cache_s)
        if verified is None:
            verified = await run_in_threadpool(_verify_key, session, key)
        if verified is None:
            raise unauthorized("this API key is not valid (unknown, malformed or revoked)")
        return await _admit(verified.id, verified.scope, settings)
    if (cookie := request.cookies.get(SESSION_COOKIE)) is not None:
        row = await run_in_threadpool(_from_cookie, session, settings, cookie)
        if row is None:
            raise unauthorized("the session has expired or its key was revoked; log in again")
        # A cookie rides along on cross-site requests; a write must prove it came from our own pages.
        if request.method not in _SAFE_METHODS and not (
            request.headers.get(CSRF_HEADER) or _same_origin(request)
        ):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"a cookie-authenticated write needs the {CSRF_HEADER} header",
            )
        return await _admit(row.id, row.scope, settings)
    if settings.auth != "open":
        raise unauthorized("an API key is required (Authorization: Bearer cgrl_...)")
    if not _client_is_local(request):
        raise unauthorized("this server runs open for 127.0.0.1 only; send an API key")
    _check_open_request(request, settings)
    # The loopback-only open principal is the one local user: not rate limited.
    return OPEN


async def _admit(key_id: str, scope: str, settings: Settings) -> Principal:
    """The key's principal, once the rate limiter let it pass and no process revoked it."""
    retry_after, revoked = await visit_key(key_id, settings)
    if revoked:
        keys.VERIFIED.forget(key_id)
        raise unauthorized("this API key is not valid (unknown, malformed or revoked)")
    if retry_after is not None:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS,
            f"rate limit of {settings.rate_limit_per_minute} requests a minute reached "
            "(COGRL_RATE_LIMIT_PER_MINUTE)",
            headers={"Retry-After": str(retry_after)},
        )
    return Principal(key_id=key_id, scope=scope)


def require(scope: str) -> Callable[..., Awaitable[Principal]]:
    # Async: it only reads the principal, so it runs on the event loop instead of costing a
    # thread hop (FastAPI runs every sync dependency in the thread pool) on every request.
    async def check(principal: Annotated[Principal, Depends(current_principal)]) -> Principal:
        if not principal.can(scope):
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"this key lacks the '{scope}' scope")
        return principal

    return check


Reader = Annotated[Principal, Depends(require("read"))]
Submitter = Annotated[Principal, Depends(require("submit"))]
Admin = Annotated[Principal, Depends(require("admin"))]
