"""The same calls against a tree's API, answers written to one JSON file, ids and times replaced by
placeholders, so two trees can be compared with `diff`: a restructuring must leave it unchanged.

Run from a tree's root with the project's venv (the tree in the working directory is the one the
processes import):

    python -m scripts.api_snapshot out.json

It starts that tree's API and one worker on a database and queue of their own (PostgreSQL and
Redis, as the suite does), trains one tiny job per algorithm to the end, then calls every GET
operation of the schema with the real ids, the POSTs that act, recommend, publish, cancel and
curate, a set of refused bodies (the 4xx and their messages), the dashboard's pages, and the
exported files' hashes. Keys are issued through the command line, so the script reads no module
path of app/.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import httpx

from tests.conftest import TINY_HP, new_stack, wait_for

ROOT = Path.cwd()
HEX = re.compile(r"\b[0-9a-f]{32}\b")
KEY = re.compile(r"cgrl_[0-9a-f]{16}_[A-Za-z0-9_-]+")
KEY_ID = re.compile(r"\b[0-9a-f]{16}\b")  # a key's public id
SHORT = re.compile(r"\b[0-9a-f]{8}\b")  # the pages' short ids
STAMP = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?(Z|[+-]\d\d:\d\d)?")
CLOCK = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d(:\d\d)?( UTC)?")
# Fields whose values are wall-clock measurements, never the same twice.
TIMED = re.compile(
    r"(_s|_ms|seconds|elapsed|_at|heartbeat|wall|duration|speed|eta|per_s|spent_env_steps)$"
)


class Ids:
    """Each id the run meets becomes <id1>, <id2>, ... in the order it is first seen."""

    def __init__(self) -> None:
        self.seen: dict[str, str] = {}

    def __call__(self, text: str) -> str:
        def one(m: re.Match[str]) -> str:
            return self.seen.setdefault(m.group(0), f"<id{len(self.seen) + 1}>")

        text = KEY.sub("<key>", text)
        text = STAMP.sub("<time>", text)
        text = CLOCK.sub("<time>", text)
        text = HEX.sub(one, text)
        return SHORT.sub("<short>", KEY_ID.sub("<key_id>", text))


def scrub(value: Any, ids: Ids, key: str = "") -> Any:
    if isinstance(value, dict):
        return {k: scrub(v, ids, k) for k, v in value.items()}
    if isinstance(value, list):
        return [scrub(v, ids, key) for v in value]
    if isinstance(value, (int, float)) and not isinstance(value, bool) and TIMED.search(key):
        return "<timed>"
    if isinstance(value, str):
        return "<cursor>" if key == "next" and value else ids(value)
    return value


def main(out_path: str) -> None:
    ids = Ids()
    record: dict[str, Any] = {}
    with new_stack(
        Path(tempfile.mkdtemp()),
        COGRL_AUTH="keys",
        COGRL_SECRET_KEY="x" * 40,
        COGRL_RATE_LIMIT_PER_MINUTE="1000000",
    ) as s:
        made = subprocess.run(
            [
                sys.executable,
                "-m",
                "worker.cli",
                "keys",
                "create",
                "--scope",
                "admin",
                "--name",
                "snap",
            ],
            cwd=ROOT,
            env=s.env,
            capture_output=True,
            text=True,
            check=True,
        )
        key = KEY.search(made.stdout + made.stderr)
        assert key, made.stdout + made.stderr
        auth = {"Authorization": f"Bearer {key.group(0)}"}
        s.start_api()
        s.start_worker()
        api = httpx.Client(base_url=s.url, headers=auth, timeout=60)

        def call(name: str, method: str, path: str, **kw: Any) -> httpx.Response:
            resp = api.request(method, path, **kw)
            kind = resp.headers.get("content-type", "")
            if "json" in kind:
                body: Any = scrub(resp.json(), ids)
            elif kind.startswith("text/"):
                body = ids(resp.text)
            else:
                body = {
                    "sha256": hashlib.sha256(resp.content).hexdigest(),
                    "bytes": len(resp.content),
                }
            record[ids(name)] = {"status": resp.status_code, "type": kind, "body": body}
            return resp

        call("openapi", "GET", "/openapi.json")
        jobs: dict[str, dict[str, Any]] = {}
        for i, algorithm in enumerate(("crl_cbam", "maddpg", "r_maddpg", "transfer")):
            spec = next(
                a for a in api.get("/v1/algorithms").json()["items"] if a["name"] == algorithm
            )
            hp = {k: v for k, v in TINY_HP.items() if k in spec["defaults"]}
            body = {
                "preset": "formation-5",
                "algorithm": algorithm,
                "hyperparameters": hp,
                "budget": {"env_steps": 300},
                "restarts": 1,
                "eval_episodes": 2,
                "warm_start": "never",
                "seed": 10 + i,
            }
            job_id = call(f"submit {algorithm}", "POST", "/v1/jobs", json=body).json()["id"]

            def done(job_id: str = job_id) -> dict[str, Any] | None:
                job = api.get(f"/v1/jobs/{job_id}").json()
                return job if job["status"] in ("succeeded", "failed") else None

            jobs[algorithm] = wait_for(done, 600, 0.5, f"the {algorithm} job")
        for algorithm, job in jobs.items():
            jid = job["id"]
            call(f"job {algorithm}", "GET", f"/v1/jobs/{jid}")
            call(f"job curves {algorithm}", "GET", f"/v1/jobs/{jid}/curves")
            call(f"job page {algorithm}", "GET", f"/jobs/{jid}")
            call(f"job live {algorithm}", "GET", f"/jobs/{jid}/live")
            result = job.get("result") or {}
            pid = result.get("policy_id")
            if pid:
                for sub in (
                    "",
                    "/checkpoint",
                    "/export",
                    "/export?format=torchscript",
                    "/attention",
                    "/episode",
                    "/trajectory.svg",
                    "/trajectory.png",
                ):
                    call(f"policy {algorithm} {sub}", "GET", f"/v1/policies/{pid}{sub}")
                obs = {"state": {"positions": [[0.1 * k, 0.0] for k in range(5)]}}
                call(f"act {algorithm}", "POST", f"/v1/policies/{pid}/act", json=obs)
                call(
                    f"act {algorithm} values",
                    "POST",
                    f"/v1/policies/{pid}/act",
                    json={**obs, "return_values": True},
                )
                call(f"publish {algorithm}", "POST", f"/v1/policies/{pid}/publish")
                call(f"unpublish {algorithm}", "POST", f"/v1/policies/{pid}/unpublish")
        case_id = jobs["crl_cbam"]["result"]["case"]["id"]
        for path in (
            "/healthz",
            "/readyz",
            "/v1/jobs",
            "/v1/jobs?limit=2",
            "/v1/cases",
            f"/v1/cases/{case_id}",
            f"/v1/cases/{case_id}/results",
            f"/v1/cases/{case_id}/events",
            "/v1/algorithms",
            "/v1/algorithms/crl_cbam/importance",
            "/jobs/live",
            "/v1/presets",
            "/v1/session",
            "/v1/self-learning/runs",
            "/v1/jobs/0123456789abcdef0123456789abcdef",
            "/",
            "/cases",
            f"/cases/{case_id}",
            "/jobs",
            "/jobs/new",
            "/algorithms",
            "/self-learning",
            "/login",
        ):
            call(f"GET {path}", "GET", path)
        call("recommend", "POST", "/v1/recommendations", json={"preset": "formation-6"})
        call(
            "recommend containment", "POST", "/v1/recommendations", json={"preset": "containment-8"}
        )
        call("quarantine", "POST", f"/v1/cases/{case_id}/quarantine", json={"reason": "snapshot"})
        call("restore", "POST", f"/v1/cases/{case_id}/restore", json={"reason": "snapshot"})
        refused = {
            "no body": None,
            "unknown preset": {"preset": "nowhere-5"},
            "bad algorithm": {"preset": "formation-5", "algorithm": "dqn"},
            "bad hp": {
                "preset": "formation-5",
                "algorithm": "crl_cbam",
                "hyperparameters": {"lr": -1},
            },
            "unknown hp": {"preset": "formation-5", "hyperparameters": {"nope": 1}},
            "huge budget": {"preset": "formation-5", "budget": {"env_steps": 10**12}},
            "bad geometry": {"scenario": {"task": "formation", "n_agents": 7, "n_landmarks": 2}},
            "bad warm start": {
                "preset": "formation-5",
                "algorithm": "maddpg",
                "warm_start": "always",
            },
            "bad restarts": {"preset": "formation-5", "restarts": 0},
        }
        for name, body in refused.items():
            call(f"refused {name}", "POST", "/v1/jobs", json=body)
        cycle = call(
            "cycle",
            "POST",
            "/v1/self-learning/runs",
            json={"cases": 1, "candidates_per_case": 1, "restarts": 1, "candidate_env_steps": 200},
        )
        if cycle.status_code == 202:
            cid = cycle.json()["id"]
            call("cycle cancel", "POST", f"/v1/self-learning/runs/{cid}/cancel")
            call("cycle get", "GET", f"/v1/self-learning/runs/{cid}")
            call("cycles", "GET", "/v1/self-learning/runs")
        s.stop("worker")
    Path(out_path).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    print(f"{len(record)} calls written to {out_path}")


if __name__ == "__main__":
    assert Path(os.getcwd(), "app").is_dir(), "run from a tree's root"
    main(sys.argv[1])
