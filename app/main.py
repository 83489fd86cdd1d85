"""The ASGI application: `uvicorn app.main:app`."""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.requests import Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.exceptions import HTTPException

from app import health, metrics
from app.artifacts.service import ArtifactCorrupt
from app.artifacts.store import ObjectMissing, StoreError
from app.auth import routes as session
from app.auth.service import Reader
from app.errors import TRANSIENT_DB_ERRORS, CogrlError
from app.http_errors import (
    database_unavailable_handler,
    domain_error_handler,
    http_error_handler,
    internal_error_handler,
    method_not_allowed_handler,
    problem_openapi,
    store_unavailable_handler,
    validation_handler,
)
from app.jobs import routes as jobs
from app.library import routes as library
from app.middleware import BodyLimit, InFlightLimit, RequestMetrics
from app.policies import routes as policies
from app.self_learning import routes as self_learning
from app.settings import Settings, get_settings
from app.timing import ServerTiming
from app.web import pages

log = logging.getLogger("cogrl")


def freeze_imports() -> None:
    """Move what the process holds at start (modules, functions, classes: about 210,000 objects)
    out of the cyclic collector's sight, once per process. Otherwise each full collection walks
    them all: 88 ms, one request's stall, seen at 100,000 cases (docs/benchmarks.md)."""
    if not gc.get_freeze_count():
        gc.collect()
        gc.freeze()


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if settings.embedded:
            log.warning(
                "cogrl runs on the embedded default (SQLite, filesystem broker): for one machine only"
            )
        if settings.auth == "open":
            log.warning(
                "cogrl runs OPEN: no API key is needed, and only clients on 127.0.0.1 are served"
            )
        freeze_imports()
        yield

    app = FastAPI(
        title="cogrl",
        version="0.1.0",
        summary="Learns how to learn multi-agent cooperation: cognitive RL with CBAM attention.",
        lifespan=lifespan,
        # The schema and its pages need a key like every route but /healthz (the session cookie
        # serves /docs in a browser).
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
    )

    async def on_validation_error(request: Request, exc: RequestValidationError) -> Response:
        # The dashboard's pages answer a bad query parameter with an HTML page; the API with JSON.
        return (
            pages.page_validation_error(request, exc)
            if pages.is_page(request)
            else await validation_handler(request, exc)
        )

    async def on_domain_error(request: Request, exc: CogrlError) -> Response:
        # The services' refusals, translated once: pages render them, the API answers JSON.
        return (
            pages.page_domain_error(request, exc)
            if pages.is_page(request)
            else await domain_error_handler(request, exc)
        )

    app.add_exception_handler(RequestValidationError, on_validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(CogrlError, on_domain_error)  # type: ignore[arg-type]
    app.add_exception_handler(pages.LoginRequired, pages.login_redirect)
    app.add_exception_handler(pages.PageError, pages.page_error)
    app.add_exception_handler(405, method_not_allowed_handler)
    app.add_exception_handler(HTTPException, http_error_handler)  # type: ignore[arg-type]
    # Starlette gives a handler of Exception to its outermost middleware: a bug answers 500 as a
    # problem too (and the middleware still re-raises it, so the server logs it as well).
    app.add_exception_handler(Exception, internal_error_handler)
    for exc in TRANSIENT_DB_ERRORS:
        app.add_exception_handler(exc, database_unavailable_handler)
    # The artifact store away: 503, retry; an object gone or not its sha256: a loss, 500.
    app.add_exception_handler(StoreError, store_unavailable_handler)
    for lost in (ObjectMissing, ArtifactCorrupt):
        app.add_exception_handler(lost, internal_error_handler)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_credentials=True,
            allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", "X-Cogrl-Csrf"],
        )
    # The last added is the outermost: bodies are read (or refused, or timed out) before a request
    # waits for an in-flight slot, so a slow upload never holds one (app.middleware).
    app.add_middleware(InFlightLimit, limit=settings.max_in_flight)
    app.add_middleware(
        BodyLimit, max_bytes=settings.max_body_bytes, timeout_s=settings.body_timeout_s
    )
    # Request counts and latencies for GET /metrics, outside the limits so that their refusals
    # count too. Per process: each API process counts only the requests it served (app.metrics).
    app.state.http_metrics = metrics.HttpMetrics()
    app.add_middleware(RequestMetrics, record=app.state.http_metrics.record)
    if settings.server_timing:  # outermost, so that `total` covers the other middleware too
        app.add_middleware(ServerTiming)
    for module in (health, metrics, session, jobs, library, policies, self_learning):
        app.include_router(module.router)
    # The dashboard (app/web): pages at /, their CSS and JavaScript at /static, none in the schema.
    app.include_router(pages.router)
    app.mount("/static", pages.static, name="static")

    fastapi_openapi = app.openapi

    declared: list[bool] = []

    def schema() -> dict[str, Any]:
        # FastAPI caches its schema on the app; the problem media type is declared on it once.
        if not declared:
            problem_openapi(fastapi_openapi())
            declared.append(True)
        return fastapi_openapi()

    app.openapi = schema  # type: ignore[method-assign]

    @app.get("/openapi.json", include_in_schema=False)
    def openapi(_: Reader) -> JSONResponse:
        return JSONResponse(app.openapi())

    @app.get("/docs", include_in_schema=False)
    def docs(_: Reader) -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/openapi.json", title="cogrl API")

    return app


app = create_app()
