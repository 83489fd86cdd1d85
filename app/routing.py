"""The API's route class: request bodies parsed by orjson instead of the standard library.

FastAPI parses a JSON body with `json.loads` before pydantic validates it. For the big bodies
(an `act` step of 15 agents is some 57 KB of floats) that parse was most of the route: 3.2 ms
against orjson's 0.7 ms for the same bytes (docs/benchmarks.md, "Serving a policy"). orjson's
decode error is a `json.JSONDecodeError`, so a body that is not JSON still answers FastAPI's 422
`json_invalid`. Where orjson is stricter than the standard library (NaN and Infinity literals,
integers beyond 64 bits, lone surrogates), the body is parsed again by `json.loads`, so that such
a value reaches validation and its 422 names the field and the rule, as before.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Coroutine
from typing import Any

import orjson
from fastapi import Request, Response
from fastapi.routing import APIRoute


class JsonRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = orjson.loads(body)
            except orjson.JSONDecodeError:
                self._json = json.loads(body)  # a 422 for the field, or json_invalid
        return self._json


class JsonRoute(APIRoute):
    """Every API router's `route_class`; the dashboard's pages take no JSON and keep the default."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            return await handler(JsonRequest(request.scope, request.receive))

        return route
