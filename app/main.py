"""The ASGI application: `uvicorn app.main:app`."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from typing import AsyncIterator

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware

from app.errors import validation_handler
from app.middleware import BodyLimit
from app.routes import health, jobs, library, policies, self_learning
from app.settings import Settings, get_settings

log = logging.getLogger("cogrl")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if settings.embedded:
            log.warning("cogrl runs on the embedded default (SQLite, filesystem broker): for one machine only")
        yield

    app = FastAPI(
        title="cogrl",
        version="0.1.0",
        summary="Learns how to learn multi-agent cooperation: cognitive RL with CBAM attention.",
        lifespan=lifespan,
    )
    app.add_exception_handler(RequestValidationError, validation_handler)  # type: ignore[arg-type]
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type"])
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    for module in (health, jobs, library, policies, self_learning):
        app.include_router(module.router)
    return app


app = create_app()
