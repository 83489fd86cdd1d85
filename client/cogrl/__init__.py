"""cogrl's Python client: `from cogrl import Client`.

This package imports nothing from the service (app/, worker/) nor torch: `pip install httpx` and
this folder are all a user's program needs to talk to a cogrl API.
"""

from cogrl.client import (
    ApiError,
    BadRequest,
    Client,
    Conflict,
    ConnectionFailed,
    Forbidden,
    NotFound,
    PayloadTooLarge,
    QuotaExceeded,
    RateLimited,
    ServerError,
    Unauthorized,
    Unavailable,
    ValidationError,
    WaitTimeout,
)

__all__ = [
    "ApiError",
    "BadRequest",
    "Client",
    "Conflict",
    "ConnectionFailed",
    "Forbidden",
    "NotFound",
    "PayloadTooLarge",
    "QuotaExceeded",
    "RateLimited",
    "ServerError",
    "Unauthorized",
    "Unavailable",
    "ValidationError",
    "WaitTimeout",
]
