"""Private servers to break: a Redis and a PostgreSQL cluster of the test's own, on free ports.

The shared PostgreSQL and Redis serve everyone on this machine; faults are injected only into
these (started as subprocesses, stopped and restarted at will, removed afterwards).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from tests.conftest import free_port, wait_for

PG_BIN = Path(os.environ.get("COGRL_PG_BIN", "/usr/lib/postgresql/15/bin"))


class PrivateRedis:
    """redis-server without persistence, as CI runs it: a restart loses every message."""

    def __init__(self) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--daemonize",
                "no",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        import redis

        wait_for(lambda: redis.Redis.from_url(self.url).ping(), 20, 0.1, "private redis")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # no shutdown save: what a crash does
            self.proc.wait(10)
        self.proc = None

    def restart(self) -> None:
        self.stop()
        self.start()


def _as_postgres(argv: list[str]) -> list[str]:
    # initdb and the server refuse to run as root.
    return ["runuser", "-u", "postgres", "--", *argv] if os.geteuid() == 0 else argv


class PrivatePostgres:
    """A throwaway cluster (initdb, trust auth) that a test may kill, restart or cut off."""

    def __init__(self) -> None:
        self.port = free_port()
        self.root = Path(tempfile.mkdtemp(prefix="cogrl-pg-"))
        self.data = self.root / "data"
        self.server = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}"
        if os.geteuid() == 0:
            shutil.chown(self.root, "postgres", "postgres")
        subprocess.run(
            _as_postgres(
                [
                    str(PG_BIN / "initdb"),
                    "-D",
                    str(self.data),
                    "-U",
                    "postgres",
                    "-A",
                    "trust",
                    "--no-sync",
                ]
            ),
            check=True,
            capture_output=True,
        )

    def _ctl(self, *args: str) -> None:
        opts = f"-p {self.port} -c listen_addresses=127.0.0.1 -c unix_socket_directories={self.root} -c fsync=off"
        subprocess.run(
            _as_postgres(
                [
                    str(PG_BIN / "pg_ctl"),
                    "-D",
                    str(self.data),
                    "-o",
                    opts,
                    "-l",
                    str(self.root / "server.log"),
                    "-w",
                    "-t",
                    "60",
                    *args,
                ]
            ),
            check=True,
            capture_output=True,
        )

    def start(self) -> None:
        self._ctl("start")

    def restart(self) -> None:
        self._ctl("restart", "-m", "fast")

    def stop(self) -> None:
        self._ctl("stop", "-m", "immediate")

    def create_database(self, name: str) -> str:
        import psycopg

        with psycopg.connect(
            f"postgresql://postgres@127.0.0.1:{self.port}/postgres", autocommit=True
        ) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return f"{self.server}/{name}"

    def terminate_backends(self, database: str) -> int:
        """pg_terminate_backend on every connection to `database` but this one."""
        import psycopg

        with psycopg.connect(
            f"postgresql://postgres@127.0.0.1:{self.port}/postgres", autocommit=True
        ) as conn:
            rows = conn.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = %s AND pid <> pg_backend_pid()",
                (database,),
            ).fetchall()
        return len(rows)

    def remove(self) -> None:
        try:
            self.stop()
        except subprocess.CalledProcessError:
            pass
        shutil.rmtree(self.root, ignore_errors=True)


def shifted_clock(shift_s: int, build_dir: Path) -> dict[str, str]:
    """The environment that runs a process with its wall clock `shift_s` seconds off and its
    monotonic clocks true: tests/clockshift.c, preloaded (built here with the system's cc)."""
    lib = build_dir / "clockshift.so"
    if not lib.exists():
        cc = shutil.which("cc") or shutil.which("gcc")
        assert cc, "a C compiler (cc) is needed to build tests/clockshift.c"
        src = Path(__file__).with_name("clockshift.c")
        subprocess.run(
            [cc, "-shared", "-fPIC", "-O2", "-o", str(lib), str(src), "-ldl"],
            check=True,
            capture_output=True,
        )
    return {"LD_PRELOAD": str(lib), "COGRL_CLOCK_SHIFT_S": str(shift_s)}


def measure(since: float) -> float:
    return round(time.monotonic() - since, 2)
