"""An artifact as an HTTP download: streamed from the store in chunks, never whole in memory,
with byte ranges (RFC 9110, section 14): `Accept-Ranges: bytes` on every answer, `Range:
bytes=a-b` (or `a-`, or the suffix `-n`) answered 206 with its `Content-Range`, a range that
lies past the end answered 416 (a problem, like every error, with `Content-Range: bytes */size`).
A header that is not one byte range (another unit, several ranges, bad syntax) is ignored and
the whole file sent, as the RFC allows; so is a `Range` whose `If-Range` names another version."""

from __future__ import annotations

import re
from typing import Any

from fastapi import HTTPException, status
from fastapi.responses import StreamingResponse

from app.artifacts.service import Blob, artifact_stream
from app.http_errors import Problem
from app.models import Artifact

_RANGE = re.compile(r"\s*bytes\s*=\s*(\d*)\s*-\s*(\d*)\s*")

# What the routes that stream declare beside their 200 (the OpenAPI schema).
RANGE_RESPONSES: dict[int | str, dict[str, Any]] = {
    206: {"description": "the byte range asked for (`Range: bytes=a-b`), with Content-Range"},
    416: {
        "model": Problem,
        "description": "the range lies outside the file; Content-Range gives its size",
    },
}


class Unsatisfiable(Exception):
    """A well-formed range that selects no byte of the file."""


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """The half-open [start, end) that a `Range` header asks of a file of `size` bytes, or None
    to send it all. Raises Unsatisfiable for a range past its end (or any range of an empty
    file)."""
    if not header:
        return None
    match = _RANGE.fullmatch(header)
    if match is None:  # another unit, several ranges, or not a range: ignored
        return None
    first, last = match.groups()
    if not first and not last:
        return None
    if not first:  # the last n bytes
        n = int(last)
        if n == 0 or size == 0:
            raise Unsatisfiable()
        return max(0, size - n), size
    start = int(first)
    if last and int(last) < start:  # invalid: ignored
        return None
    if start >= size:
        raise Unsatisfiable()
    end = size if not last else min(int(last) + 1, size)
    return start, end


def _same_version(if_range: str, etag: str) -> bool:
    tag = if_range.strip()
    if tag.startswith("W/"):  # a weak tag never matches for a range (RFC 9110, 13.1.5)
        return False
    return tag.strip('"') == etag


def download(
    art: Artifact,
    *,
    disposition: str,
    filename: str | None = None,
    byte_range: str | None = None,
    if_range: str | None = None,
) -> StreamingResponse:
    """The artifact as a streamed answer: 200 whole, or 206 for the one range asked."""
    blob = Blob.of(art)
    headers = {
        "Accept-Ranges": "bytes",
        "ETag": blob.sha256,
        "Content-Disposition": f'{disposition}; filename="{filename or blob.filename}"',
    }
    if if_range is not None and not _same_version(if_range, blob.sha256):
        byte_range = None
    try:
        asked = parse_range(byte_range, blob.size)
    except Unsatisfiable:
        raise HTTPException(
            status.HTTP_416_RANGE_NOT_SATISFIABLE,
            f"the range {byte_range!r} lies outside the file's {blob.size} bytes",
            headers={"Content-Range": f"bytes */{blob.size}", "Accept-Ranges": "bytes"},
        ) from None
    if asked is None:
        return StreamingResponse(
            artifact_stream(blob),
            media_type=blob.media_type,
            headers={**headers, "Content-Length": str(blob.size)},
        )
    start, end = asked
    return StreamingResponse(
        artifact_stream(blob, start, end),
        status_code=status.HTTP_206_PARTIAL_CONTENT,
        media_type=blob.media_type,
        headers={
            **headers,
            "Content-Length": str(end - start),
            "Content-Range": f"bytes {start}-{end - 1}/{blob.size}",
        },
    )
