"""Serving a policy: onnxruntime (what POST /v1/policies/{id}/act runs) beside torch eager on the
same inputs, for one step of 15 agents and for batches, then the act endpoint itself over loopback.

The policy is CRL-CBAM with the registry's defaults (the weights are untrained: the time of a
forward pass does not depend on their values), exported by the worker's own code
(worker/export.py); the observations are formation-15's, recorded from the simulator. The HTTP
part runs a real API process (uvicorn, the embedded default: SQLite) with the policy stored as the
worker stores it, and a client on the same machine. Writes its section of docs/benchmarks.md.

    python -m bench.serve [--seconds 2.0] [--no-write]
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from bench import report, services
from bench.runner import Host, Timing, time_case

ROOT = Path(__file__).resolve().parent.parent
N = 15
BATCH = 128  # environments per batched call: 1,920 agent-observations


def timed(fn: Callable[[], object], seconds: float, max_calls: int = 20_000) -> Timing:
    """As many calls as fit in `seconds`, after up to 20 (or 0.3 s) untimed."""
    return time_case(fn, seconds=seconds, max_calls=max_calls, warmup=20, warmup_s=0.3)


def observations(batch: int, seed: int) -> Any:
    from sim import preset
    from sim.world import World

    world = World(preset("formation-15"), batch, seed=seed)
    obs = world.reset()
    for _ in range(5):
        obs = world.step(np.random.default_rng(seed).integers(0, 5, size=(batch, N))).obs
    return obs, world.state


def model_rows(blob: bytes, onnx: bytes, seconds: float) -> list[dict[str, Any]]:
    import onnxruntime as ort
    import torch

    from learn.crl_cbam.trainer import QPolicy
    from learn.training import load_policy

    net = cast(QPolicy, load_policy(blob)).net  # the blob is crl_cbam's
    rows = []
    for label, batch, threads in (
        ("one step, 15 agents", 1, 1),
        (f"batch of {BATCH} x 15 agents", BATCH, 1),
        (f"batch of {BATCH} x 15 agents", BATCH, 2),
    ):
        obs, _ = observations(batch, seed=batch)
        feed = {"grid": obs.grid, "vec": obs.vec, "adj": obs.adj}
        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        session = ort.InferenceSession(onnx, sess_options=opts, providers=["CPUExecutionProvider"])
        torch.set_num_threads(threads)
        tensors = [torch.from_numpy(a) for a in (obs.grid, obs.vec, obs.adj)]

        def eager() -> Any:
            with torch.no_grad():
                return net(*tensors)

        ref = eager().numpy()
        got = session.run(None, feed)[0]
        assert np.abs(ref - got).max() < 1e-5
        for engine, fn in (
            ("onnxruntime", lambda: session.run(None, feed)),
            ("torch eager", eager),
        ):
            s = timed(fn, seconds)
            rows.append(
                {
                    "case": label,
                    "threads": threads,
                    "engine": engine,
                    "calls": s.calls,
                    "p50": s.ms(50),
                    "p99": s.ms(99),
                    "rate": s.rate(batch * N),
                }
            )
            print(rows[-1], flush=True)
    return rows


def store_policy(url: str, blob: bytes, files: Any) -> str:
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from app.jobs import runs as job_runs
    from app.jobs import service as jobs
    from app.jobs.schemas import JobIn
    from app.library.schemas import BudgetIn
    from app.models import PolicyRecord, RunStatus
    from worker.export import store_exports

    with Session(engine_for(url), expire_on_commit=False) as session, session.begin():
        job = jobs.create_job(
            session,
            JobIn(
                preset="formation-15",
                algorithm="crl_cbam",
                budget=BudgetIn(env_steps=1000),
                restarts=1,
            ).submission(),
        )
        run = job.runs[0]
        job_runs.claim_run(session, run.id, "bench")
        store_exports(session, files, job.id, run.id)
        metrics = {
            "episodes": 1,
            "success_rate": 0.0,
            "mean_steps": 80.0,
            "mean_reward": -1.0,
            "collisions": 0.0,
            "final_distance": 1.0,
        }
        job_runs.finish_run(
            session,
            run,
            RunStatus.SUCCEEDED,
            metrics=metrics,
            curve=[],
            policy_blob=blob,
            wall_s=0.0,
            env_steps=1000,
            worker="bench",
        )
        session.flush()
        return session.query(PolicyRecord).filter(PolicyRecord.run_id == run.id).one().id


JSON = {"content-type": "application/json"}


def route_timing(
    client: Any, url: str, content: str | None, seconds: float, batch: int, clients: int
) -> dict[str, Any] | None:
    """p50, p99 and agent-actions/s of POSTing `content` (a GET when None) to `url`: by wrk, the
    compiled load generator, where it is installed (the Python client's own cost per request is
    near the route's), else by the httpx `client`, which times one client only (None for more)."""
    from bench.api import wrk

    row = wrk("act", url, clients, JSON if content is not None else {}, content, seconds)
    if row is not None:
        assert row.errors == 0, row
        return {
            "generator": "wrk",
            "clients": clients,
            "calls": row.requests,
            "p50": row.p50_ms,
            "p99": row.p99_ms,
            "rate": row.rate * batch * N if batch else float("nan"),
        }

    if clients > 1:
        return None

    def call() -> None:
        r = client.post(url, content=content, headers=JSON) if content else client.get(url)
        assert r.status_code == 200, r.text

    s = timed(call, seconds, max_calls=3000)
    return {
        "generator": "httpx",
        "clients": 1,
        "calls": s.calls,
        "p50": s.ms(50),
        "p99": s.ms(99),
        "rate": s.rate(batch * N) if batch else float("nan"),
    }


def http_rows(
    blob: bytes, files: Any, seconds: float, inference_threads: int = 1
) -> list[dict[str, Any]]:
    """The route's rows, onnxruntime on `inference_threads` (COGRL_INFERENCE_THREADS); above
    one, the batched row alone (one step gains nothing from a second thread)."""
    import httpx

    data = Path(tempfile.mkdtemp(prefix="cogrl-bench-serve-"))
    url = f"sqlite:///{data / 'cogrl.sqlite3'}"
    env = dict(
        os.environ,
        COGRL_PROFILE="development",
        COGRL_AUTH="open",
        DATABASE_URL=url,
        BROKER_URL="filesystem://",
        COGRL_DATA_DIR=str(data),
        COGRL_RATE_LIMIT_PER_MINUTE="0",
        # Off, as in production: the development profile's Server-Timing header (app/timing.py)
        # adds its own cost to every request, and the route's is the one measured here.
        COGRL_SERVER_TIMING="false",
        COGRL_INFERENCE_THREADS=str(inference_threads),
    )
    services.cogrl("migrate", env=env)
    os.environ.update({k: env[k] for k in ("DATABASE_URL", "BROKER_URL", "COGRL_DATA_DIR")})
    from app.settings import get_settings

    get_settings.cache_clear()  # this call's data folder, where store_policy writes the files
    policy_id = store_policy(url, blob, files)
    proc, base = services.serve("app.main:app", env, data / "api.log")
    rows = []
    try:
        obs1, state1 = observations(1, seed=1)
        pz = {
            "observations": [
                {
                    f"agent_{i}": {
                        "grid": obs1.grid[0, i].tolist(),
                        "vec": obs1.vec[0, i].tolist(),
                        "adj": obs1.adj[0, i].astype(int).tolist(),
                    }
                    for i in range(N)
                }
            ]
        }
        _, state64 = observations(64, seed=64)

        def world(st: Any) -> dict[str, Any]:
            return {
                "state": {
                    "positions": np.round(st.pos, 4).tolist(),
                    "landmarks": np.round(st.landmarks, 4).tolist(),
                    "obstacles": np.round(st.obstacles, 4).tolist(),
                    "t": st.t.tolist(),
                    "last_actions": st.last_action.tolist(),
                }
            }

        with httpx.Client(base_url=base, timeout=30) as client:
            cases = [
                ("one step, 15 agents, PettingZoo observations", pz, 1, 1),
                ("one step, 15 agents, world state", world(state1), 1, 1),
                ("64 environments x 15 agents, world states", world(state64), 64, 1),
            ]
            if inference_threads > 1:
                cases = [
                    (f"{label}, {inference_threads} onnxruntime threads", body, batch, 1)
                    for label, body, batch, _ in cases
                    if batch > 1
                ]
            else:  # two requests at a time: one model call on each core
                cases.append(
                    ("64 environments x 15 agents, world states, 2 clients", world(state64), 64, 2)
                )
            for label, body, batch, clients in cases:
                content = json.dumps(body, separators=(",", ":"))
                url = f"/v1/policies/{policy_id}/act"
                assert client.post(url, content=content, headers=JSON).status_code == 200
                timing = route_timing(client, base + url, content, seconds, batch, clients)
                if timing is not None:
                    rows.append({"case": label, "bytes": len(content), **timing})
                    print(rows[-1], flush=True)
            if inference_threads > 1:
                return rows
            # The floor: the same route machinery (auth, ownership, database) without a model.
            floor = route_timing(client, f"{base}/v1/policies/{policy_id}", None, seconds, 0, 1)
            assert floor is not None  # one client: timed by either generator
            rows.append(
                {"case": "beside it: GET /v1/policies/{id} (no model)", "bytes": 0, **floor}
            )
    finally:
        services.stop([proc], 10)
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--seconds", type=float, default=2.0, help="timing per row")
    args = ap.parse_args(argv)
    before = Host.now()
    import torch

    from learn import registry
    from learn.common import policy_blob
    from learn.crl_cbam.params import CrlCbamParams
    from learn.crl_cbam.trainer import QNetwork
    from sim import preset
    from worker.export import export_policy

    torch.manual_seed(0)
    hp = cast(CrlCbamParams, registry.parse("crl_cbam", None))
    blob = policy_blob(
        "crl_cbam", hp.model_dump(), preset("formation-15"), QNetwork(hp).state_dict()
    )
    files = export_policy(blob)
    models = model_rows(blob, files.onnx, args.seconds)
    http = http_rows(blob, files, args.seconds)
    if before.cores > 1:  # the batched row again, onnxruntime on two threads
        http[-1:-1] = http_rows(blob, files, args.seconds, inference_threads=2)

    lines = [
        "## Serving a policy (`make bench-serve`)",
        "",
        f"CRL-CBAM with the registry defaults ({hp.channels} channels, hidden {hp.hidden}), exported by the worker's "
        "code; formation-15 observations from the simulator. onnxruntime is what `POST /v1/policies/{id}/act` runs; "
        "torch eager is the policy's own network on the same inputs (outputs agree to 1e-5). "
        f"Host: {before.describe(Host.now())}.",
        "",
        *report.table(
            ("the model alone", "threads", "engine", "p50 ms", "p99 ms", "agent-actions/s"),
            (
                (
                    r["case"],
                    r["threads"],
                    r["engine"],
                    f"{r['p50']:.2f}",
                    f"{r['p99']:.2f}",
                    f"{r['rate']:,.0f}",
                )
                for r in models
            ),
        ),
        "",
        *report.table(
            (
                "`POST /v1/policies/{id}/act` over loopback (SQLite)",
                "body",
                "generator",
                "clients",
                "p50 ms",
                "p99 ms",
                "agent-actions/s",
            ),
            (
                (
                    r["case"],
                    f"{r['bytes'] / 1024:.1f} KiB",
                    r["generator"],
                    r["clients"],
                    f"{r['p50']:.2f}",
                    f"{r['p99']:.2f}",
                    "" if r["rate"] != r["rate"] else f"{r['rate']:,.0f}",
                )
                for r in http
            ),
        ),
    ]
    one = next(
        r for r in models if r["engine"] == "onnxruntime" and r["case"].startswith("one step")
    )
    route = next(r for r in http if "world state" in r["case"] and r["case"].startswith("one step"))
    best = max(r["rate"] for r in models if r["engine"] == "onnxruntime")
    best_http = max(r["rate"] for r in http if r["rate"] == r["rate"])
    verdict = lambda ok: "met" if ok else "not met"  # noqa: E731
    lines += [
        "",
        'Goals of serving, on this machine as loaded above ("Operable at scale"): p99 at most 3 ms for '
        f"one step of 15 agents at one client through the route: {verdict(route['p99'] <= 3)} "
        f"({route['p99']:.2f} ms; the model alone {one['p99']:.2f} ms, and the route's floor without a "
        "model is the last row); at least 45,000 agent-actions/s batched through the route: "
        f"{verdict(best_http >= 45_000)} ({best_http:,.0f}; the model alone {best:,.0f}).",
        "",
    ]
    report.publish("serve", "\n".join(lines), write_docs=not args.no_write)


if __name__ == "__main__":
    main()
