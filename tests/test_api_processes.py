"""`cogrl serve --processes 2`: two API processes behind one port, on PostgreSQL and Redis,
sharing the database, the rate limit and a revocation (real processes, no worker needed)."""

from __future__ import annotations

import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from tests.conftest import Stack, new_stack, wait_for

pytestmark = pytest.mark.e2e


def children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry.name))
    return kids


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, str]]:
    with new_stack(
        tmp_path_factory.mktemp("processes"),
        COGRL_PROFILE="production",
        COGRL_SECRET_KEY=secrets.token_urlsafe(32),
        COGRL_RATE_LIMIT_PER_MINUTE="40",
        COGRL_KEY_CACHE_S="60",
    ) as s:
        cli = [sys.executable, "-m", "worker.cli"]
        made = subprocess.run(
            [*cli, "keys", "create", "--scope", "submit", "--name", "two"],
            env=s.env,
            capture_output=True,
            text=True,
            check=True,
        )
        key = made.stdout.strip().splitlines()[-1]
        s.start(
            "api", [*cli, "serve", "--host", "127.0.0.1", "--port", str(s.port), "--processes", "2"]
        )
        wait_for(
            lambda: httpx.get(s.url + "/healthz", timeout=1).status_code == 200, 90, what="the API"
        )
        wait_for(lambda: len(children(s.procs["api"].pid)) >= 2, 60, what="two API processes")
        yield s, key


def test_two_processes_share_the_database_the_rate_limit_and_a_revocation(
    two: tuple[Stack, str],
) -> None:
    s, key = two
    assert len(children(s.procs["api"].pid)) >= 2
    headers = {"Authorization": f"Bearer {key}"}
    if time.time() % 60 > 45:  # the count is per clock minute: start in one with room left
        time.sleep(61 - time.time() % 60)
    body = {"preset": "formation-5", "budget": {"env_steps": 1000}}
    with httpx.Client(base_url=s.url, headers=headers, timeout=30) as c:
        job = c.post("/v1/jobs", json=body)
        assert job.status_code == 202, job.text
        job_id = job.json()["id"]

        # New connections land on either process; every one sees the job, and the limit of 40
        # a minute is one count across both (the submit above was the first request).
        def read(_: int) -> int:
            with httpx.Client(base_url=s.url, headers=headers, timeout=30) as fresh:
                return fresh.get(f"/v1/jobs/{job_id}").status_code

        with ThreadPoolExecutor(8) as pool:
            codes = list(pool.map(read, range(48)))
        assert codes.count(200) == 39 and codes.count(429) == 9, codes

    # Revoked from the command line: both processes believed the key for 60 s, and both refuse
    # it at once (the rate limiter's visit reads the revocation mark in Redis).
    key_id = key.split("_")[1]
    revoked = subprocess.run(
        [sys.executable, "-m", "worker.cli", "keys", "revoke", key_id],
        env=s.env,
        capture_output=True,
        text=True,
    )
    assert revoked.returncode == 0, revoked.stdout + revoked.stderr

    def after(_: int) -> int:
        with httpx.Client(base_url=s.url, headers=headers, timeout=30) as fresh:
            return fresh.get("/v1/session").status_code

    with ThreadPoolExecutor(4) as pool:
        assert set(pool.map(after, range(16))) == {401}
