"""Who is calling, and what they may do.

`Principal` is what every route that needs a caller depends on. Until API keys are issued the
development and test profiles run open (a local admin), as the embedded default promises; the
production profile refuses every request that needs a caller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Callable

from fastapi import Depends, HTTPException, Request, status

from app.settings import get_settings

SCOPES = ("read", "submit", "admin")
# A scope implies the ones before it.
_IMPLIES = {"read": {"read"}, "submit": {"read", "submit"}, "admin": {"read", "submit", "admin"}}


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


OPEN = Principal(key_id=None, scope="admin")


def current_principal(request: Request) -> Principal:
    if get_settings().profile != "production":
        return OPEN
    raise HTTPException(status.HTTP_401_UNAUTHORIZED, "an API key is required", headers={"WWW-Authenticate": "Bearer"})


def require(scope: str) -> Callable[..., Principal]:
    def check(principal: Annotated[Principal, Depends(current_principal)]) -> Principal:
        if not principal.can(scope):
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"this key lacks the '{scope}' scope")
        return principal

    return check


Reader = Annotated[Principal, Depends(require("read"))]
Submitter = Annotated[Principal, Depends(require("submit"))]
Admin = Annotated[Principal, Depends(require("admin"))]
