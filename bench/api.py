"""`make bench-api`: submit and read throughput and latency of the API under 50 and 200 clients.

Everything on loopback: one uvicorn process serving the app (production profile: API keys, the
Redis rate limiter on, PostgreSQL, Redis as the broker), a trivial FastAPI endpoint served the
same way as the ceiling, and an asyncio load generator sharing the same cores. No worker runs,
so every submitted restart stays a message in the queue: afterwards the rows in the database and
the messages in Redis are counted against the 202s, so nothing lost and nothing duplicated is
checked, not assumed. Writes its section of docs/benchmarks.md.

    python -m bench.api [--no-write]    (COGRL_BENCH_SECONDS=8: seconds per row)
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import secrets
import shutil
import subprocess
import tempfile
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path

import httpx

from bench import report, services
from bench.runner import Host, Stopwatch, percentile

ROOT = Path(__file__).resolve().parent.parent
REDIS_URL = os.environ.get("COGRL_BENCH_REDIS", "redis://127.0.0.1:6379/0")
SECONDS = float(os.environ.get("COGRL_BENCH_SECONDS", "8"))
CLIENTS = (50, 200)
MAX_IN_FLIGHT = 32  # the default of COGRL_MAX_IN_FLIGHT
BODY = {"preset": "formation-5", "budget": {"env_steps": 1000}, "restarts": 1}


@dataclass
class Result:
    name: str
    clients: int
    ok: int
    errors: dict[int | str, int]  # HTTP status, or the client-side exception
    seconds: float
    latencies_ms: list[float]

    @property
    def rate(self) -> float:
        return self.ok / self.seconds

    def pct(self, q: float) -> float:
        return percentile(self.latencies_ms, 100 * q)


async def load(
    name: str,
    clients: int,
    call: Callable[[httpx.AsyncClient], Awaitable[int]],
    seconds: float = SECONDS,
) -> Result:
    """`clients` concurrent loops, each sending one request after another, for `seconds`."""
    latencies: list[float] = []
    errors: dict[int | str, int] = {}
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(limits=limits, timeout=60) as client:
        stop = time.monotonic() + seconds

        async def one() -> None:
            while time.monotonic() < stop:
                clock = Stopwatch()
                code: int | str
                try:
                    code = await call(client)
                except httpx.HTTPError as exc:
                    code = type(exc).__name__
                if isinstance(code, int) and 200 <= code < 300:
                    latencies.append(clock.wall_s * 1000)
                else:
                    errors[code] = errors.get(code, 0) + 1

        clock = Stopwatch()
        await asyncio.gather(*(one() for _ in range(clients)))
    return Result(name, clients, len(latencies), errors, clock.wall_s, latencies)


# wrk's --latency distribution, e.g. "     50%    1.21ms", and its summary lines.
_WRK_PCT = re.compile(r"^\s*(50|99)%\s+([\d.]+)(us|ms|s)\s*$", re.M)
_WRK_UNIT_MS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


@dataclass
class Compiled:
    """One row of wrk, the compiled load generator: it shares the cores too, but spends far less
    of them per request than the Python one, so its ceiling is nearer the server's."""

    name: str
    clients: int
    rate: float
    p50_ms: float
    p99_ms: float
    errors: int
    requests: int = 0  # answered, of any status


def wrk(
    name: str,
    url: str,
    clients: int,
    headers: dict[str, str],
    body: str | None = None,
    seconds: float = SECONDS,
) -> Compiled | None:
    """`wrk` on one URL for `seconds`, a POST of the JSON `body` when given (None when wrk is not
    installed: `apt-get install wrk`)."""
    exe = shutil.which("wrk")
    if exe is None:
        return None
    duration = f"-d{max(1, round(seconds))}s"
    argv = [exe, "--latency", f"-t{min(clients, 2)}", f"-c{clients}", duration, url]
    for k, v in headers.items():
        argv += ["-H", f"{k}: {v}"]
    with tempfile.NamedTemporaryFile("w", suffix=".lua") as script:
        if body is not None:  # wrk sends a body only from a Lua script
            script.write(
                f'wrk.method = "POST"\nwrk.body = {json.dumps(body)}\n'
                'wrk.headers["Content-Type"] = "application/json"\n'
            )
            script.flush()
            argv += ["-s", script.name]
        done = subprocess.run(argv, capture_output=True, text=True, check=True)
    return parse_wrk(name, clients, done.stdout)


def parse_wrk(name: str, clients: int, out: str) -> Compiled:
    """A row from wrk's report: requests/s, the 50th and 99th latency percentiles, and every
    answer that was not 2xx or 3xx plus every socket error, as errors."""
    pct = {q: float(v) * _WRK_UNIT_MS[u] for q, v, u in _WRK_PCT.findall(out)}
    rate = re.search(r"Requests/sec:\s+([\d.]+)", out)
    bad = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    answered = re.search(r"(\d+) requests in", out)
    socket_errors = sum(int(n) for n in re.findall(r"(?:connect|read|write|timeout) (\d+)", out))
    return Compiled(
        name,
        clients,
        float(rate.group(1)) if rate else 0.0,
        pct.get("50", float("nan")),
        pct.get("99", float("nan")),
        (int(bad.group(1)) if bad else 0) + socket_errors,
        int(answered.group(1)) if answered else 0,
    )


def main(argv: list[str] | None = None) -> None:
    args = report.parser(__doc__).parse_args(argv)
    import psycopg
    import redis

    before = Host.now()
    db = f"cogrl_bench_{uuid.uuid4().hex[:8]}"
    queue = f"cogrl-bench-{uuid.uuid4().hex[:8]}"
    url = services.create_database(db)
    logdir = ROOT / "bench" / "out"
    logdir.mkdir(parents=True, exist_ok=True)
    env = dict(
        os.environ,
        COGRL_PROFILE="production",
        COGRL_SECRET_KEY=secrets.token_urlsafe(32),
        DATABASE_URL=url,
        BROKER_URL=REDIS_URL,
        COGRL_QUEUE=queue,
        COGRL_DATA_DIR=str(logdir),
        COGRL_RATE_LIMIT_PER_MINUTE="1000000000",
        # No worker takes the submitted runs, so the per-key quotas (runs in flight, agent-steps,
        # jobs a day) would answer 429 after the first 32: off, as the rate limit is, for the
        # throughput of a submit.
        COGRL_QUOTA_RUNS_IN_FLIGHT="0",
        COGRL_QUOTA_AGENT_STEPS="0",
        COGRL_QUOTA_JOBS_PER_DAY="0",
    )
    procs = []
    try:
        services.cogrl("migrate", env=env)
        key = services.cogrl("keys", "create", "--scope", "submit", "--name", "bench", env=env)
        key = key.strip().splitlines()[-1]
        headers = {"Authorization": f"Bearer {key}"}
        api, api_url = services.serve("app.main:app", env, logdir / "bench-api.log")
        procs = [api]
        ceiling, ceiling_url = services.serve(
            "bench.ceiling:app", env, logdir / "bench-ceiling.log", health="/ping"
        )
        procs.append(ceiling)
        accepted: list[str] = []

        async def submit(client: httpx.AsyncClient) -> int:
            resp = await client.post(api_url + "/v1/jobs", json=BODY, headers=headers)
            if resp.status_code == 202:
                accepted.append(resp.json()["id"])
            return resp.status_code

        async def read(client: httpx.AsyncClient) -> int:
            job_id = accepted[secrets.randbelow(len(accepted))]
            return (await client.get(f"{api_url}/v1/jobs/{job_id}", headers=headers)).status_code

        async def ping(client: httpx.AsyncClient) -> int:
            return (await client.get(ceiling_url + "/ping")).status_code

        async def run_all() -> list[Result]:
            results = []
            for clients in CLIENTS:
                results.append(await load("ceiling GET /ping", clients, ping))
                results.append(await load("submit POST /v1/jobs", clients, submit))
                results.append(await load("read GET /v1/jobs/{id}", clients, read))
            return results

        results = asyncio.run(run_all())
        # The same reads by the compiled generator, one client and many: a GET with one database
        # read (and the key's check) beside the bare route, measured in the same run.
        one_job = f"/v1/jobs/{accepted[0]}"
        # The compiled generator's submits carry a key of their own, so that what they committed
        # is counted apart from the Python generator's.
        wrk_key = services.cogrl("keys", "create", "--scope", "submit", "--name", "wrk", env=env)
        wrk_key = wrk_key.strip().splitlines()[-1]
        wrk_headers = {"Authorization": f"Bearer {wrk_key}"}
        body = json.dumps(BODY)
        two, two_url = services.serve("app.main:app", env, logdir / "bench-api-2.log", processes=2)
        procs.append(two)
        # Untimed: each process's first requests compile its statements and fill its caches, and
        # wrk's few connections may all land on one process; eight fresh ones warm both.
        wrk("warm-up", two_url + one_job, 8, headers, None, 2)
        plan: list[tuple[str, str, int, dict[str, str], str | None]] = [
            ("ceiling GET /ping", ceiling_url + "/ping", 1, {}, None),
            ("key check GET /v1/session", api_url + "/v1/session", 1, headers, None),
            ("read GET /v1/jobs/{id}", api_url + one_job, 1, headers, None),
            ("read GET /v1/jobs/{id}, 2 processes", two_url + one_job, 1, headers, None),
            ("ceiling GET /ping", ceiling_url + "/ping", 50, {}, None),
            ("read GET /v1/jobs/{id}", api_url + one_job, 50, headers, None),
            ("read GET /v1/jobs/{id}, 2 processes", two_url + one_job, 50, headers, None),
            ("submit POST /v1/jobs", api_url + "/v1/jobs", 50, wrk_headers, body),
            ("submit POST /v1/jobs, 2 processes", two_url + "/v1/jobs", 50, wrk_headers, body),
        ]
        compiled = [
            row
            for name, target, clients, with_headers, post in plan
            if (row := wrk(name, target, clients, with_headers, post)) is not None
        ]
        wrk_accepted = sum(c.requests - c.errors for c in compiled if c.name.startswith("submit"))
        time.sleep(1)
        with psycopg.connect(url.replace("+psycopg", "")) as conn:
            wrk_owner = wrk_key.split("_")[1] if compiled else ""
            jobs = conn.execute(
                "SELECT count(*), count(DISTINCT id) FROM jobs WHERE owner IS DISTINCT FROM %s",
                (wrk_owner,),
            ).fetchone()
            stored = {
                row[0]
                for row in conn.execute(
                    "SELECT id FROM jobs WHERE owner IS DISTINCT FROM %s", (wrk_owner,)
                )
            }
            wrk_stored = conn.execute(
                "SELECT count(*) FROM jobs WHERE owner = %s", (wrk_owner,)
            ).fetchone()
            runs = conn.execute(
                "SELECT count(*), count(*) FILTER (WHERE dispatched_at IS NOT NULL) FROM runs"
            ).fetchone()
        # an aggregate without GROUP BY returns one row
        assert jobs is not None and runs is not None and wrk_stored is not None
        messages = redis.Redis.from_url(REDIS_URL).llen(queue)
        after = Host.now()
    finally:
        services.stop(procs, 15)
        services.drop_database(db)
        broker = redis.Redis.from_url(REDIS_URL)
        for k in broker.scan_iter(match=f"*{queue}*"):
            broker.delete(k)

    lost = len(set(accepted) - stored)  # answered 202 but not in the database
    # wrk cannot name the jobs it was answered, only count them: a count above the rows is a loss.
    lost += max(0, wrk_accepted - wrk_stored[0]) if compiled else 0
    duplicated = (
        (len(accepted) - len(set(accepted))) + (jobs[0] - jobs[1]) + max(0, messages - runs[0])
    )
    unanswered = len(stored - set(accepted))  # committed, but the client saw an error or timed out
    check = (
        f"{len(accepted)} submits answered 202, all {len(set(accepted) & stored)} in the database; {jobs[0]} job "
        f"rows ({unanswered} committed whose answer the client did not get), {runs[0]} run rows, {runs[1]} "
        f"marked sent, {messages} messages in the queue: lost {lost}, duplicated {duplicated}"
    )
    if compiled:
        check += (
            f". wrk's submits (a key of their own): {wrk_accepted} answered 2xx, "
            f"{wrk_stored[0]} job rows ({wrk_stored[0] - wrk_accepted} committed whose answers "
            "came after wrk stopped counting, at the end of a row)"
        )
    lines = [
        "## API under load (`make bench-api`)",
        "",
        "One uvicorn process per app on loopback, the cores shared with the load generator. Host: "
        f"{before.describe(after)}. Production profile: every request carries an API key and passes the "
        f"Redis rate limiter; PostgreSQL and Redis on the same machine; {SECONDS:.0f} s per row. The API admits "
        f"{MAX_IN_FLIGHT} requests at a time (COGRL_MAX_IN_FLIGHT, below its 40 pooled connections): at 200 clients "
        "the others wait their turn, so latency grows while throughput holds and nothing fails.",
        "",
    ]
    rows = []
    for r in results:
        errs = ", ".join(f"{n}×{c}" for c, n in sorted(r.errors.items(), key=str)) or "0"
        rows.append(
            (r.name, r.clients, f"{r.rate:.0f}", f"{r.pct(0.5):.1f}", f"{r.pct(0.99):.1f}", errs)
        )
    head = ("what", "clients", "requests/s", "p50 ms", "p99 ms", "errors")
    lines += report.table(head, rows, "lrrrrr")
    lines += ["", f"Counted afterwards: {check}.", ""]
    if compiled:
        bare = {c.clients: c for c in compiled if c.name.startswith("ceiling")}
        lines += [
            "The same routes with wrk (a compiled load generator, 2 threads, on the same cores), "
            "beside the bare route in the same run. `key check` is a route that reads nothing but "
            "the key (believed for COGRL_KEY_CACHE_S) and passes the limiter; `2 processes` is "
            "the same app served by two uvicorn processes (`cogrl serve --processes 2`):",
            "",
        ]
        lines += report.table(
            ("what", "clients", "requests/s", "p50 ms", "p99 ms", "errors", "of the bare route"),
            [
                (
                    c.name,
                    c.clients,
                    f"{c.rate:.0f}",
                    f"{c.p50_ms:.2f}",
                    f"{c.p99_ms:.2f}",
                    c.errors,
                    f"{c.rate / bare[c.clients].rate:.2f}" if c.clients in bare else "",
                )
                for c in compiled
            ],
            "lrrrrrr",
        )
        lines.append("")
    else:
        lines += ["wrk is not installed (`apt-get install wrk`): no compiled-generator rows.", ""]
    report.publish("api", "\n".join(lines), write_docs=not args.no_write)
    if lost or duplicated:
        raise SystemExit(f"FAILED: {check}")


if __name__ == "__main__":
    main()
