"""`cogrl library seed` end to end: the command submits one job per preset to a real worker
(Redis, PostgreSQL), waits for them, and the cases they file are the starting library. The
module's stack (tests/conftest.py) has a database of its own, so the library starts empty."""

from __future__ import annotations

import subprocess
import sys

import httpx
import pytest

from tests.conftest import Stack

pytestmark = pytest.mark.e2e


def test_library_seed_trains_on_the_workers_and_files_the_presets(stack: Stack) -> None:
    argv = [sys.executable, "-m", "worker.cli", "library", "seed", "--algorithm", "crl_cbam"]
    argv += ["--preset", "formation-5", "--preset", "containment-8"]
    argv += ["--env-steps", "300", "--restarts", "2", "--eval-episodes", "2", "--timeout", "300"]
    out = subprocess.run(argv, env=stack.env, capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, (out.stdout, out.stderr, stack.log("worker")[-3000:])
    assert "2 seed job(s), 4 run(s) of 300 env steps" in out.stderr  # progress: stderr
    assert out.stdout.count("succeeded") == 2 and out.stdout.count("first") == 2  # the table

    jobs = httpx.get(f"{stack.url}/v1/jobs", params={"limit": 50}, timeout=10).json()["items"]
    assert sorted((j["purpose"], j["status"]) for j in jobs) == [("seed", "succeeded")] * 2
    cases = httpx.get(f"{stack.url}/v1/cases", params={"limit": 50}, timeout=10).json()["items"]
    assert (
        sorted((c["origin"], c["algorithm"], c["restarts"]) for c in cases)
        == [("seeded", "crl_cbam", 2)] * 2
    )
    # Trained by the worker process, not in the command's own.
    assert stack.log("worker").count("crl_cbam on cpu, schedules over 300 env steps, cap 300") == 4
