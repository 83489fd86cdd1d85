"""What the benches run against: PostgreSQL bench databases of their own (created, then dropped
or kept for a resumed run) and API processes (uvicorn on a port of its own, started and waited
for)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PG_SERVER = os.environ.get("COGRL_BENCH_PG", "postgresql+psycopg://postgres@127.0.0.1:5432")


def _admin(server: str) -> str:
    return server.replace("+psycopg", "") + "/postgres"


def create_database(
    name: str, *, server: str = PG_SERVER, keep: bool = False, migrate: bool = False
) -> str:
    """A bench database: a fresh one, or with `keep` the one an interrupted run left (created
    where missing). `migrate` brings its schema to the head. Returns its URL."""
    import psycopg

    with psycopg.connect(_admin(server), autocommit=True) as conn:
        exists = conn.execute("SELECT 1 FROM pg_database WHERE datname = %s", (name,)).fetchone()
        if exists and not keep:
            conn.execute(f'DROP DATABASE "{name}" WITH (FORCE)')
        if not exists or not keep:
            conn.execute(f'CREATE DATABASE "{name}"')
    url = f"{server}/{name}"
    if migrate:
        from app.migrate import migrate_database

        migrate_database(url)
    return url


def drop_database(name: str, *, server: str = PG_SERVER) -> None:
    import psycopg

    with psycopg.connect(_admin(server), autocommit=True) as conn:
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve(
    app: str,
    env: dict[str, str],
    log: Path | None = None,
    *,
    port: int | None = None,
    health: str = "/healthz",
    processes: int = 1,
) -> tuple[subprocess.Popen[bytes], str]:
    """uvicorn serving `app` on 127.0.0.1 (a free port unless given) in `processes` processes
    (what `cogrl serve --processes` starts), its output into `log`; returns the process and its
    base URL once `health` answers."""
    import httpx

    port = port or free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port)]
        + ["--log-level", "warning", "--backlog", "4096"]
        # longer than a starved client loop can stall, so keep-alive reuse never races a close
        + ["--timeout-keep-alive", "60"]
        + (["--workers", str(processes)] if processes > 1 else []),
        cwd=ROOT,
        env=env,
        stdout=log.open("ab") if log else None,
        stderr=subprocess.STDOUT if log else None,
    )
    url = f"http://127.0.0.1:{port}"
    for _ in range(300):
        try:
            if httpx.get(url + health, timeout=1).status_code < 500:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.terminate()
    raise RuntimeError(f"{app} did not start" + (f"; see {log}" if log else ""))


def cogrl(*args: str, env: dict[str, str], quiet: bool = True) -> str:
    """The `cogrl` command line (worker/cli.py) run to its end; its output (shown unless quiet)."""
    argv = [sys.executable, "-m", "worker.cli", *args]
    done = subprocess.run(argv, cwd=ROOT, env=env, check=True, capture_output=quiet, text=True)
    return done.stdout or ""


def start(*args: str, env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    """`cogrl ARGS` (a worker, beat) in the background, its output appended to `log`."""
    argv = [sys.executable, "-m", "worker.cli", *args]
    out = log.open("ab")
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)


def stop(procs: list[subprocess.Popen[bytes]], timeout: float = 30) -> None:
    """Terminate the processes, and kill those still running after `timeout` seconds."""
    for p in procs:
        p.terminate()
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:  # still draining keep-alive connections
            p.kill()
            p.wait(timeout)
