"""`make bench-recall`: does the library reach the user's clock?

Every figure is a job sent to `POST /v1/jobs` with no budget and no hyperparameters (`auto`, the
library proposes the budget and the stop rule stops it), timed from the request to `succeeded`
through the real API and one real Celery worker (PostgreSQL bench database, Redis broker), the
cores otherwise idle. Phases, in order:

- cold: formation-5 and containment-8 on an empty library;
- neighbour: scenarios that no bench tunes on (other team sizes, maps, obstacle counts and one
  landmark count the library does not hold), each first from the library (warm start), then the
  same scenario cold (`warm_start: never`, on a library without it), for the ratio;
- recall: formation-5 again, whose own case's policy already meets the target;
- documented: formation-5 and containment-8 as a job had to be sent before, crl_cbam named (so no
  target) at the budgets docs/results.md documents (40,000 and 120,000 env steps), in a library
  of their own: the time the cold jobs are compared with.

The policy of each job is then evaluated on 100 test seeds here (reporting only: nothing is tuned
on them). Every finished job is kept under bench/out/recall/ (git-ignored), so an interrupted run
resumes. Writes its section of docs/benchmarks.md.

    .venv/bin/python -m bench.recall [--only cold|neighbour|recall|documented] [--fresh] [--report]
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any

from bench import report, services
from bench.runner import Host, Kept, Stopwatch, say
from bench.services import PG_SERVER

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "recall"
DB = "cogrl_bench_recall"
BROKER = os.environ.get("COGRL_BENCH_BROKER", "redis://127.0.0.1:6379/10")
PORT = int(os.environ.get("COGRL_BENCH_PORT", "8765"))
ENV = {
    "DATABASE_URL": f"{PG_SERVER}/{DB}",
    "BROKER_URL": BROKER,
    "COGRL_PROFILE": "development",
    "COGRL_DATA_DIR": str(OUT / "data"),
    "COGRL_QUEUE": "cogrl-bench-recall",
    "COGRL_SELF_LEARNING_INTERVAL_S": "0",
    "PORT": str(PORT),
}
TEST_EPISODES = 100

COLD = ("formation-5", "containment-8")
# Neighbours no bench tunes on: both tasks, other sizes, maps and obstacle counts, and a
# containment with 3 landmarks (the library holds 2).
NEIGHBOURS: dict[str, dict[str, Any]] = {
    "formation-7-3.5m-3obs": {
        "task": {"kind": "formation", "n_agents": 7},
        "environment": {"map_size": 3.5, "n_obstacles": 3},
    },
    "formation-6-1obs": {
        "task": {"kind": "formation", "n_agents": 6},
        "environment": {"n_obstacles": 1},
    },
    # three rings of 0.5 m need a 4 m map
    "containment-9-3lm-4m": {
        "task": {"kind": "containment", "n_agents": 9, "n_landmarks": 3},
        "environment": {"map_size": 4.0},
    },
    "containment-10-3.5m-3obs": {
        "task": {"kind": "containment", "n_agents": 10, "n_landmarks": 2},
        "environment": {"map_size": 3.5, "n_obstacles": 3},
    },
}
RECALL = "formation-5"
DOCUMENTED = {"formation-5": 40_000, "containment-8": 120_000}


KEPT = Kept(OUT)
load, save = KEPT.load, KEPT.save


def fresh_database(name: str) -> str:
    """A bench database of its own, migrated (a second library for the cold neighbours)."""
    return services.create_database(name, migrate=True)


class Service:
    """The API and one worker, as `cogrl up` runs them, on one database."""

    def __init__(self, database_url: str) -> None:
        self.env = {**os.environ, **ENV, "DATABASE_URL": database_url}
        self.procs: list[subprocess.Popen[bytes]] = []
        self.url = f"http://127.0.0.1:{PORT}"

    def __enter__(self) -> Service:
        OUT.mkdir(parents=True, exist_ok=True)
        log = OUT / "service.log"
        self.procs.append(services.start("worker", "-c", "1", env=self.env, log=log))
        self.procs.append(services.serve("app.main:app", self.env, log, port=PORT)[0])
        time.sleep(5)  # the worker's pool, ready to take the first message
        return self

    def __exit__(self, *_: object) -> None:
        services.stop(self.procs)

    def job(self, name: str, body: dict[str, Any]) -> dict[str, Any]:
        """Submit and wait; the job's JSON with the measured seconds from request to success."""
        import httpx

        kept = load(name)
        if kept is not None:
            say(f"{name}: kept from an earlier run ({kept['bench']['wall_s']} s)")
            return kept
        clock = Stopwatch()
        resp = httpx.post(f"{self.url}/v1/jobs", json=body, timeout=60)
        resp.raise_for_status()
        job_id = resp.json()["id"]
        sel = resp.json()["selection"]
        say(
            f"{name}: job {job_id}, budget {sel['budget']['env_steps']:,} cap {sel['budget']['cap']:,}"
        )
        while True:
            job = httpx.get(f"{self.url}/v1/jobs/{job_id}", timeout=30).json()
            if job["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.25)
        wall = clock.wall_s
        if job["status"] != "succeeded":
            raise SystemExit(f"{name}: job {job_id} {job['status']}: {job['error']}")
        job["bench"] = {
            "name": name,
            "wall_s": round(wall, 1),
            "test": test_success(self.url, job["result"]["policy_id"], job["spec"]["body"]),
            "load_before": Host.now().load[0],
        }
        stop = job["result"]["restarts"][0]["stop"]
        say(
            f"{name}: {job['status']} in {wall:.1f} s, stop {stop}, validation "
            f"{job['result']['restarts'][0]['success_rate']:.0f} %, test {job['bench']['test']['success_rate']:.0f} %"
        )
        save(name, job)
        return job


def test_success(url: str, policy_id: str, body: dict[str, Any]) -> dict[str, float]:
    """The job's policy on 100 test seeds (the benches' reporting seeds)."""
    import httpx

    from learn.training import evaluate, load_policy
    from sim.evaluation import test_seeds
    from sim.spec import ScenarioSpec

    blob = httpx.get(f"{url}/v1/policies/{policy_id}/checkpoint", timeout=60).content
    result, _ = evaluate(
        load_policy(blob), ScenarioSpec.from_dict(body), TEST_EPISODES, test_seeds(TEST_EPISODES)
    )
    return result.summary()


def run(only: str | None) -> None:
    url = load("database") or fresh_database(DB)
    save("database", url)
    with Service(url) as svc:
        if only in (None, "cold"):
            for name in COLD:
                svc.job(f"cold-{name}", {"preset": name})
        if only in (None, "neighbour"):
            for name, body in NEIGHBOURS.items():
                svc.job(f"neighbour-{name}", body)
        if only in (None, "recall"):
            svc.job(f"recall-{RECALL}", {"preset": RECALL})
    if only in (None, "documented"):
        for name, steps in DOCUMENTED.items():
            if load(f"documented-{name}") is None:
                with Service(fresh_database(f"{DB}_scratch")) as svc:
                    svc.job(
                        f"documented-{name}",
                        {"preset": name, "algorithm": "crl_cbam", "budget": {"env_steps": steps}},
                    )
    if only in (None, "neighbour"):
        # Each neighbour cold, in a library of its own that is empty: the ratio's denominator.
        for name, body in NEIGHBOURS.items():
            if load(f"scratch-{name}") is not None:
                continue
            with Service(fresh_database(f"{DB}_scratch")) as svc:
                svc.job(f"scratch-{name}", {**body, "warm_start": "never"})


def row(job: dict[str, Any] | None, label: str, cold_s: float | None = None) -> list[object]:
    if job is None:
        # The six empty cells ride in this one, as `| |`: table() writes `|  |`.
        return [label, "not run | | | | | |"]
    r = job["result"]["restarts"][0]
    sel = job["selection"]
    stop = r["stop"]
    ratio = f"{cold_s / job['bench']['wall_s']:.1f}x" if cold_s else "–"
    warm = sel.get("warm_start")
    start = f"case {warm['case_id'][:8]}" if warm else "random"
    return [
        label,
        start,
        f"{sel['budget']['env_steps']:,} / {sel['budget']['cap']:,} ({sel['budget']['source']})",
        f"{stop['reason']} at {stop['env_steps']:,}",
        f"{r['success_rate']:.0f}",
        f"{job['bench']['test']['success_rate']:.0f}",
        f"{job['bench']['wall_s']:.1f}",
        ratio,
    ]


def section() -> str:
    lines = [
        f"Host: {Host.now().machine}. One worker (`-c 1`, torch on every core), PostgreSQL and Redis; each job "
        "alone on the machine. Wall time: from `POST /v1/jobs` to `succeeded`, the worker's final "
        "evaluation, episode recording and ONNX export included. Bodies: the scenario only, "
        "`auto`, no budget, no hyperparameters. Validation: the job's 30 episodes; test: "
        f"{TEST_EPISODES} test-seed episodes of the job's policy, evaluated after. Budget: the "
        "schedules' env steps / the cap (where the proposal came from). Baseline / this: a cold "
        "job against the same preset at its documented budget with no target (how jobs ran "
        "before), a neighbour against the same scenario cold in an empty library.",
        "",
    ]
    rows = []
    for name in COLD:
        documented = load(f"documented-{name}")
        before = documented["bench"]["wall_s"] if documented else None
        rows.append(row(load(f"cold-{name}"), f"cold {name}", before))
        rows.append(row(documented, f"  {name} at its documented budget, before"))
    for name in NEIGHBOURS:
        scratch = load(f"scratch-{name}")
        cold_s = scratch["bench"]["wall_s"] if scratch else None
        rows.append(row(load(f"neighbour-{name}"), f"neighbour {name}", cold_s))
        rows.append(row(scratch, "  the same, cold"))
    rows.append(row(load(f"recall-{RECALL}"), f"recall {RECALL}"))
    head = (
        "job",
        "started from",
        "budget / cap",
        "stopped",
        "validation %",
        "test %",
        "wall s",
        "baseline / this",
    )
    return "\n".join(lines + report.table(head, rows))


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--only", choices=["cold", "neighbour", "recall", "documented"])
    ap.add_argument("--fresh", action="store_true", help="forget kept jobs and start over")
    ap.add_argument("--report", action="store_true", help="only rewrite the report")
    args = ap.parse_args(argv)
    os.environ.update(ENV)
    if args.fresh and OUT.exists():
        for f in OUT.glob("*.json"):
            f.unlink()
    if not args.report:
        run(args.only)
    heading = "From the library to the user's clock (bench-recall)"
    report.publish("recall", section(), heading, write_docs=not args.no_write)


if __name__ == "__main__":
    main()
