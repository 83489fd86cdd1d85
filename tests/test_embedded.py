"""The embedded default, as `make run` starts it: SQLite, the filesystem broker, `cogrl up`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import httpx
import pytest

from tests.conftest import ROOT, TINY_HP, free_port, wait_for

pytestmark = pytest.mark.e2e


def test_cogrl_up_runs_a_job_and_stops_cleanly(tmp_path) -> None:
    port = free_port()
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("DATABASE_URL", "BROKER_URL", "COGRL_QUEUE")
    }
    env.update(
        COGRL_DATA_DIR=str(tmp_path / "data"),
        PORT=str(port),
        COGRL_PROFILE="development",
        COGRL_REAPER_INTERVAL_S="2",
        PYTHONUNBUFFERED="1",
    )
    log = open(tmp_path / "up.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "worker.cli", "up"],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for(
            lambda: httpx.get(url + "/readyz", timeout=2).json()["status"] == "ready",
            90,
            what="readyz",
        )
        body = {
            "preset": "formation-5",
            "hyperparameters": TINY_HP,
            "budget": {"env_steps": 400},
            "eval_episodes": 4,
        }
        job = httpx.post(url + "/v1/jobs", json=body, timeout=30).json()
        assert job["status"] == "queued"
        done = wait_for(
            lambda: (
                (j := httpx.get(f"{url}/v1/jobs/{job['id']}", timeout=5).json())["status"]
                in ("succeeded", "failed")
                and j
            ),
            240,
            0.5,
            "the job",
        )
        assert done["status"] == "succeeded", (done, (tmp_path / "up.log").read_text()[-3000:])
        cases = httpx.get(url + "/v1/cases", timeout=5).json()
        assert cases["total"] == 1 and cases["items"][0]["id"] == done["result"]["case"]["id"]
        assert (tmp_path / "data" / "cogrl.sqlite3").exists()
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        rc = proc.wait(60)
        log.close()
    text = (tmp_path / "up.log").read_text()
    assert "stopped." in text, text[-2000:]
    assert rc == 0
    leftover = subprocess.run(["pgrep", "-f", str(tmp_path)], capture_output=True, text=True).stdout
    assert not leftover.strip()
