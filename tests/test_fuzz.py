"""schemathesis against the live API (uvicorn on PostgreSQL + Redis, production profile): all
checks, every phase including the stateful one, with two keys that must not see each other's
jobs, and again with no key at all. Exit 0 means every check passed on every case it generated.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine
from sqlalchemy.orm import Session

from app import keys
from tests.conftest import Stack, new_stack

pytestmark = pytest.mark.fuzz
ST = str(Path(sys.executable).with_name("st"))
MAX_EXAMPLES = os.environ.get("COGRL_FUZZ_EXAMPLES", "20")
# A scenario has geometric rules across fields (the ring fits the map, n / m is whole, the bodies
# cover at most a quarter of the map, ...) that JSON Schema cannot state; sim.spec checks them and
# the API answers 422 naming the field. On the two operations that build a scenario, and only
# there, positive_data_acceptance therefore also accepts 422; every other check stays on them.
# So does acting with a policy: its team size, the observations' form and a recurrent state follow
# from the policy, not from the schema.
CONFIG = """
[[operations]]
include-operation-id-regex = "^(submit_job|recommend|act_policy)$"
checks.positive_data_acceptance.expected-statuses = ["2xx", "3xx", "401", "403", "404", "409", "422", "429", "5xx"]
"""


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Stack, dict[str, str]]]:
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
        yield s, issued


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
        "20261212",
        "--request-timeout",
        "30",
        "--no-shrink",
    ]
    return subprocess.run(
        argv,
        cwd=workdir,
        capture_output=True,
        text=True,
        timeout=900,
        env=dict(os.environ, NO_COLOR="1", SCHEMATHESIS_HOOKS=""),
    )


def test_schemathesis_with_keys_finds_nothing(
    api: tuple[Stack, dict[str, str]], tmp_path: Path
) -> None:
    s, issued = api
    auth: dict[str, Any] = {
        "auth": [
            {"name": name, "fixedHeaders": [{"name": "Authorization", "value": f"Bearer {k}"}]}
            for name, k in issued.items()
            if name != "admin"
        ]
    }
    (tmp_path / "auth.json").write_text(json.dumps(auth))
    config = f'[auth.wfc]\npath = "{tmp_path / "auth.json"}"\npeers = ["alice", "bob"]\n' + CONFIG
    out = st_run(s, tmp_path, issued["admin"], config)
    print(out.stdout[-20000:])
    assert out.returncode == 0, out.stdout[-8000:] + out.stderr[-2000:]
    assert "object_level_authorization" in out.stdout or "passed" in out.stdout


def test_schemathesis_without_a_key_finds_nothing(
    api: tuple[Stack, dict[str, str]], tmp_path: Path
) -> None:
    s, issued = api
    out = st_run(s, tmp_path, issued["admin"], CONFIG)
    print(out.stdout[-20000:])
    assert out.returncode == 0, out.stdout[-8000:] + out.stderr[-2000:]
