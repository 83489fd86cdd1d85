"""Slow clients cannot lock the API out (OWASP API4): on a real uvicorn, PostgreSQL.

Forty connections declare a 64 KiB body and send it a byte at a time, without a key. Before the
fix the in-flight bound (32 places) wrapped body reading, so they held every place and every
other client waited 30 s for a 503. Now bodies are read outside the bound, and one that does not
arrive in time is a 408 with its connection closed.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import create_engine
from sqlalchemy.orm import Session

from app.auth import keys
from tests.conftest import Stack, new_stack

pytestmark = pytest.mark.e2e

BODY_TIMEOUT_S = 8
SLOW = 40


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, str]]:
    with new_stack(
        tmp_path_factory.mktemp("slow"),
        COGRL_AUTH="keys",
        COGRL_BODY_TIMEOUT_S=str(BODY_TIMEOUT_S),
        COGRL_RATE_LIMIT_PER_MINUTE="0",
    ) as s:
        engine = create_engine(s.env["DATABASE_URL"])
        with Session(engine) as session, session.begin():
            key = keys.create_key(session, scope="submit", name="patient").key
        engine.dispose()
        s.start_api()
        yield s, key


def trickle(port: int, answers: list[bytes], stop: threading.Event) -> None:
    """A POST that declares 64 KiB and sends a byte a second until answered or told to stop."""
    with socket.create_connection(("127.0.0.1", port), timeout=BODY_TIMEOUT_S * 3) as sock:
        sock.sendall(
            b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            b"Content-Length: 65536\r\n\r\n{"
        )
        sock.settimeout(1.0)
        while not stop.is_set():
            try:
                data = sock.recv(4096)
            except TimeoutError:
                try:
                    sock.sendall(b" ")
                except OSError:
                    answers.append(b"reset")
                    return
                continue
            except OSError:
                answers.append(b"reset")
                return
            # The status line may come before the rest: read on until the server closes.
            while data and not stop.is_set():
                try:
                    more = sock.recv(4096)
                except OSError:
                    break
                if not more:
                    break
                data += more
            answers.append(data)
            return


def test_slow_uploads_hold_no_place_and_are_answered_408(api: tuple[Stack, str]) -> None:
    s, key = api
    answers: list[bytes] = []
    stop = threading.Event()
    threads = [
        threading.Thread(target=trickle, args=(s.port, answers, stop), daemon=True)
        for _ in range(SLOW)
    ]
    for t in threads:
        t.start()
    try:
        time.sleep(1.5)  # every slow upload has sent its headers and is trickling
        assert not answers, "a slow upload was answered before its body timed out"
        headers = {"Authorization": f"Bearer {key}"}
        started = time.monotonic()
        listed = httpx.get(f"{s.url}/v1/jobs", headers=headers, timeout=5)
        took = time.monotonic() - started
        assert listed.status_code == 200, listed.text
        assert took < 1.0, f"an authenticated GET behind {SLOW} slow uploads took {took:.2f} s"
        # A write whose body arrives at once is not held behind them either.
        bad = httpx.post(f"{s.url}/v1/jobs", headers=headers, json={"restarts": 0}, timeout=5)
        assert bad.status_code == 422, bad.text
    finally:
        for t in threads:
            t.join(BODY_TIMEOUT_S * 3)
        stop.set()
    assert len(answers) == SLOW
    statuses = [a.split(b"\r\n", 1)[0] for a in answers]
    assert all(line.startswith(b"HTTP/1.1 408") for line in statuses), statuses[:3]
    assert all(b"connection: close" in a.lower() for a in answers)
    assert b"COGRL_BODY_TIMEOUT_S" in answers[0]


def test_an_upload_that_finishes_in_time_is_served(api: tuple[Stack, str]) -> None:
    """The deadline is on the whole body, not on each byte: a body sent in pieces within it is read."""
    s, key = api
    with socket.create_connection(("127.0.0.1", s.port), timeout=10) as sock:
        body = b'{"preset": "formation-5", "restarts": 0}'
        sock.sendall(
            b"POST /v1/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
            + f"Authorization: Bearer {key}\r\nContent-Length: {len(body)}\r\n\r\n".encode()
        )
        for i in range(0, len(body), 8):
            sock.sendall(body[i : i + 8])
            time.sleep(0.2)
        answer = sock.recv(65536)
    assert answer.startswith(b"HTTP/1.1 422"), answer[:200]  # restarts 0: read and validated
    assert b"restarts" in answer
