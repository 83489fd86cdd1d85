"""schemathesis against the live API (uvicorn on PostgreSQL + Redis, production profile): all
checks, every phase including the stateful one, with two submit keys that must not see each
other's jobs and policies and an admin key for what only an admin may do, and again with no key.
Exit 0 means every check passed on every case it generated.

Before fuzzing, a real worker trains two tiny jobs to the end (one of alice's, one of the admin's)
and a self-learning cycle is started and cancelled, so the policies, the job, the case and the
cycle that act, export, checkpoint and the ownership checks need exist; schemathesis draws their
ids for path parameters (dictionaries bound to `policy_id`, `job_id`, ...) three times in four,
and its own values otherwise. The worker is stopped before the fuzzing, so the jobs it submits
wait in the queue instead of training.

The seed comes from the run and is printed (`schemathesis seed N`) with every failure. To replay
one: `COGRL_FUZZ_SEED=N make fuzz` (or `.venv/bin/pytest -m fuzz tests/test_fuzz.py`). The same
seed generates the same cases; the ids made before the run are new each time, and each takes the
place of the one the failing run drew.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine
from sqlalchemy.orm import Session

from app.auth import keys
from learn import registry
from tests.conftest import TINY_HP, Stack, new_stack, wait_for

pytestmark = pytest.mark.fuzz
ST = str(Path(sys.executable).with_name("st"))
MAX_EXAMPLES = os.environ.get("COGRL_FUZZ_EXAMPLES", "20")
SEED = int(os.environ.get("COGRL_FUZZ_SEED") or secrets.randbelow(2**31))
# How often a path parameter takes a real id rather than one schemathesis makes up: often enough
# that every operation on a policy reaches its code, seldom enough that unknown ids stay tried.
REAL_IDS = 0.75
# A scenario has geometric rules across fields (the ring fits the map, n / m is whole, the bodies
# cover at most a quarter of the map, ...) that JSON Schema cannot state; sim.spec checks them and
# the API answers 422 naming the field. On the two operations that build a scenario, and only
# there, positive_data_acceptance therefore also accepts 422; every other check stays on them.
# So does acting with a policy: its team size, the observations' form and a recurrent state follow
# from the policy, not from the schema; and starting a cycle, whose case_ids must name cases the
# library has. And so do the listings: a cursor is opaque, and which of the strings its pattern
# allows a listing gave out, no schema can say. A body past COGRL_MAX_BODY_BYTES is a 413, which
# JSON Schema cannot bound either (it counts items, not bytes): schemathesis's own lists of what
# accepts valid data and what rejects invalid data, each with 413 added, on every operation.
CHECKS = """
[checks.positive_data_acceptance]
expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "413", "429", "5xx"]
[checks.negative_data_rejection]
expected-statuses = ["400", "401", "403", "404", "405", "406", "409", "413", "415", "422", "428", "429", "5xx"]

[[operations]]
include-operation-id-regex = "^(submit_job|recommend|act_policy|start_self_learning_cycle|list_jobs|list_cases|list_case_results|list_self_learning_cycles|list_policies)$"
checks.positive_data_acceptance.expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "413", "422", "429", "5xx"]
"""


ADMIN_ONLY = {
    "POST /v1/cases/{case_id}/quarantine",
    "POST /v1/cases/{case_id}/restore",
    "POST /v1/self-learning/runs",
    "POST /v1/policies/{policy_id}/publish",
    "POST /v1/policies/{policy_id}/unpublish",
}


@dataclass(frozen=True)
class Made:
    """What the worker and the admin made before the fuzzing, by owner."""

    jobs: dict[str, str]  # owner -> job id
    policies: dict[str, str]  # owner -> policy id
    case_id: str
    cycle_id: str


def tiny_job() -> dict[str, Any]:
    return {
        "preset": "formation-5",
        "algorithm": "crl_cbam",
        "hyperparameters": dict(TINY_HP),
        "budget": {"env_steps": 200},
        "restarts": 1,
        "eval_episodes": 2,
        "warm_start": "never",
    }


def make_objects(s: Stack, issued: dict[str, str]) -> Made:
    """Two jobs trained to the end by the real worker, then a cycle started and cancelled."""

    def as_(name: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {issued[name]}"}

    owners = ("alice", "admin")
    ids: dict[str, str] = {}
    for owner in owners:
        resp = httpx.post(f"{s.url}/v1/jobs", json=tiny_job(), headers=as_(owner), timeout=30)
        assert resp.status_code == 202, resp.text
        ids[owner] = resp.json()["id"]

    def finished(owner: str) -> dict[str, Any] | None:
        job = httpx.get(f"{s.url}/v1/jobs/{ids[owner]}", headers=as_(owner), timeout=10).json()
        return job if job["status"] in ("succeeded", "failed") else None

    done = {o: wait_for(partial(finished, o), 300, 0.5, f"{o}'s job") for o in owners}
    for job in done.values():
        assert job["status"] == "succeeded", (job["error"], s.log("worker")[-3000:])
    s.stop("worker")  # the jobs the fuzzing submits wait in the queue
    cycle = httpx.post(
        f"{s.url}/v1/self-learning/runs",
        json={"cases": 1, "candidates_per_case": 1, "restarts": 1, "candidate_env_steps": 200},
        headers=as_("admin"),
        timeout=30,
    )
    assert cycle.status_code == 202, cycle.text
    cancel = f"{s.url}/v1/self-learning/runs/{cycle.json()['id']}/cancel"
    assert httpx.post(cancel, headers=as_("admin"), timeout=30).status_code == 200
    return Made(
        jobs=ids,
        policies={o: done[o]["result"]["policy_id"] for o in owners},
        case_id=done["alice"]["result"]["case"]["id"],
        cycle_id=cycle.json()["id"],
    )


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, dict[str, str], Made]]:
    with new_stack(
        tmp_path_factory.mktemp("fuzz"),
        COGRL_PROFILE="production",
        COGRL_AUTH="keys",
        COGRL_SECRET_KEY=secrets.token_urlsafe(32),
        COGRL_RATE_LIMIT_PER_MINUTE="1000000",
    ) as s:
        engine = create_engine(s.env["DATABASE_URL"])
        with Session(engine) as session, session.begin():
            issued = {
                name: keys.create_key(session, scope=scope, name=name).key
                for name, scope in (("alice", "submit"), ("bob", "submit"), ("admin", "admin"))
            }
        engine.dispose()
        s.start_api()
        s.start_worker()
        yield s, issued, make_objects(s, issued)


def toml_list(values: list[str]) -> str:
    return "[" + ", ".join(json.dumps(v) for v in values) + "]"


def real_ids(made: Made) -> str:
    """Dictionaries of the ids made before the run, bound to the path parameters that take them.

    Publishing is bound to the admin's own policy alone: a policy an admin published is shared by
    design, and the object-level check would read a peer seeing it as a leak."""
    dictionaries = {
        "policies": list(made.policies.values()),
        "admins_policy": [made.policies["admin"]],
        "jobs": list(made.jobs.values()),
        "cases": [made.case_id],
        "cycles": [made.cycle_id],
        "algorithms": list(registry.ALGORITHMS),
    }
    bound = {
        "policy_id": "policies",
        "job_id": "jobs",
        "case_id": "cases",
        "cycle_id": "cycles",
        "name": "algorithms",
    }
    text = "".join(
        f"[dictionaries.{n}]\nvalues = {toml_list(v)}\n" for n, v in dictionaries.items()
    )
    text += "[parameters]\n" + "".join(
        f'"path.{p}" = {{ dictionary = "{d}", probability = {REAL_IDS} }}\n'
        for p, d in bound.items()
    )
    return (
        text
        + """
[[operations]]
include-operation-id-regex = "^(publish_policy|unpublish_policy)$"
parameters = { "path.policy_id" = { dictionary = "admins_policy" } }
"""
    )


def st_run(
    s: Stack, workdir: Path, schema_key: str, config: str
) -> subprocess.CompletedProcess[str]:
    """`st run` on the schema the API serves (fetched with a key, as every route but /healthz needs one)."""
    schema = httpx.get(
        f"{s.url}/openapi.json", headers={"Authorization": f"Bearer {schema_key}"}, timeout=30
    )
    schema.raise_for_status()
    (workdir / "openapi.json").write_text(schema.text)
    (workdir / "schemathesis.toml").write_text(config)
    print(f"schemathesis seed {SEED} (replay: COGRL_FUZZ_SEED={SEED} make fuzz)")
    argv = [
        ST,
        "--config-file",
        str(workdir / "schemathesis.toml"),
        "run",
        str(workdir / "openapi.json"),
        "--url",
        s.url,
        "--checks",
        "all",
        "--phases",
        "examples,coverage,fuzzing,stateful",
        "--max-examples",
        MAX_EXAMPLES,
        "--workers",
        "1",
        "--seed",
        str(SEED),
        "--request-timeout",
        "30",
        "--no-shrink",
    ]
    out = subprocess.run(
        argv,
        cwd=workdir,
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, NO_COLOR="1", SCHEMATHESIS_HOOKS=""),
    )
    # Whole, beside the schema and the config: a failure's request can run to megabytes.
    (workdir / "st-output.txt").write_text(out.stdout + out.stderr)
    return out


def outcome(out: subprocess.CompletedProcess[str]) -> str:
    """What a failed run needs to be understood and replayed."""
    return (
        f"seed {SEED}: COGRL_FUZZ_SEED={SEED} make fuzz\n" + out.stdout[-8000:] + out.stderr[-2000:]
    )


def cases_generated(stdout: str) -> int:
    found = re.search(r"(\d+) generated", stdout)
    assert found, stdout[-2000:]
    return int(found.group(1))


def answered(s: Stack, path: str, method: str = "[A-Z]+") -> list[int]:
    """Statuses the API's access log shows for requests to `path` (no query string); a `{name}`
    in the path stands for any one segment, as in the schema's path templates."""
    segments = re.split(r"\{[^}/]+\}", path)
    route = "[^/?\\s]+".join(re.escape(part) for part in segments)
    pattern = re.compile(rf'"{method} {route}(?:\?\S*)? HTTP/1\.1" (\d{{3}})')
    return [int(code) for code in pattern.findall(s.log("api"))]


def test_schemathesis_with_keys_finds_nothing(
    api: tuple[Stack, dict[str, str], Made], tmp_path: Path
) -> None:
    s, issued, made = api
    # Escalation order: alice first, then no key, bob, admin; an operation that refuses one moves
    # on to the next, so the admin-only ones run as the admin and every other one as alice.
    auth: dict[str, Any] = {
        "auth": [
            {"name": name, "fixedHeaders": [{"name": "Authorization", "value": f"Bearer {k}"}]}
            for name, k in issued.items()
        ]
    }
    (tmp_path / "auth.json").write_text(json.dumps(auth))
    config = (
        f'[auth.wfc]\npath = "{tmp_path / "auth.json"}"\npeers = ["alice", "bob"]\n'
        + real_ids(made)
        + CHECKS
    )
    out = st_run(s, tmp_path, issued["admin"], config)
    print(out.stdout[-20000:])
    print(f"keyed run: {cases_generated(out.stdout)} test cases")
    assert out.returncode == 0, outcome(out)
    assert "object_level_authorization" in out.stdout or "passed" in out.stdout
    # The real objects were reached: alice's policy answered its owner, and the admin-only
    # operations were admitted.
    pid = made.policies["alice"]
    for path in (f"/v1/policies/{pid}", f"/v1/policies/{pid}/checkpoint"):
        assert 200 in answered(s, path), (path, outcome(out))
    assert 200 in answered(s, f"/v1/policies/{pid}/export") or 202 in answered(
        s, f"/v1/policies/{pid}/export"
    )
    assert {200, 422} & set(answered(s, f"/v1/policies/{pid}/act")), outcome(out)
    assert 200 in answered(s, f"/v1/jobs/{made.jobs['alice']}"), outcome(out)
    # schemathesis's own "only 401/403" warning is a sample of one phase and varies with the
    # seed, so the access log is asked instead: each admin-only operation got past the auth
    # check (an answer other than 401/403) at least once.
    for operation in sorted(ADMIN_ONLY):
        method, path = operation.split(" ", 1)
        statuses = set(answered(s, path, method))
        assert statuses - {401, 403}, (operation, statuses, outcome(out))


def test_schemathesis_without_a_key_finds_nothing(
    api: tuple[Stack, dict[str, str], Made], tmp_path: Path
) -> None:
    s, issued, made = api
    out = st_run(s, tmp_path, issued["admin"], real_ids(made) + CHECKS)
    print(out.stdout[-20000:])
    print(f"keyless run: {cases_generated(out.stdout)} test cases")
    assert out.returncode == 0, outcome(out)
