"""The Python client (cogrl.client), Idempotency-Key on POST /v1/jobs, recommendations taking a job
body, and the 413 an ordinary client can read.

In process (the app on the test's rolled-back PostgreSQL transaction, the client on its ASGI
transport) for the refusals and the key's rules; against a live API and worker for the whole loop
(submit, wait, curves, checkpoint, the README's ONNX loop on the PettingZoo env beside the server's
act, the CLI), a dropped response that the client retries, concurrent submits with one key, and
urllib's 413.
"""

from __future__ import annotations

import json
import re
import threading
import urllib.error
import urllib.request
from collections.abc import Iterator
from datetime import timedelta
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from rich.console import Console
from sqlalchemy import func, select, update
from typer.testing import CliRunner

from app.auth import keys
from app.db import utcnow
from app.jobs import idempotency
from app.models import IdempotencyKey, Job
from app.settings import get_settings
from cogrl.client import (
    ApiError,
    Client,
    Conflict,
    ConnectionFailed,
    NotFound,
    RateLimited,
    Unauthorized,
    Unavailable,
    ValidationError,
    WaitTimeout,
)
from tests.conftest import TINY_HP, Stack, keyed_app

BODY: dict[str, Any] = {"preset": "formation-5", "budget": {"env_steps": 1000}}


def jobs_in(db: Any) -> int:
    return db.scalar(select(func.count()).select_from(Job))


@pytest.fixture
def sent(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Runs sent to the broker (none really: they wait in the database)."""
    out: list[str] = []
    monkeypatch.setattr("app.queue.dispatch", lambda run_id, to=None: out.append(run_id) or False)
    return out


@pytest.fixture
def api(client: TestClient, sent: list[str]) -> Iterator[Client]:
    """cogrl.client.Client on the in-process app (open, loopback: the local admin)."""
    c = Client("http://testserver", transport=client._transport, max_retries=1, backoff_s=0.0)
    c._sleep = lambda s: None
    yield c


@pytest.fixture
def keyed(monkeypatch: pytest.MonkeyPatch, db: Any, sent: list[str]) -> Iterator[TestClient]:
    """keyed_app, its runs caught by `sent`."""
    with keyed_app(monkeypatch, db, hold_runs=False) as c:
        yield c


# --- Idempotency-Key --------------------------------------------------------------------------


def test_same_key_same_body_is_one_job_sent_once(
    client: TestClient, db: Any, sent: list[str]
) -> None:
    before = jobs_in(db)
    first = client.post("/v1/jobs", json=BODY, headers={"Idempotency-Key": "k-1"})
    assert first.status_code == 202 and "idempotent-replayed" not in first.headers
    # The same body spelled with its defaults is the same body (the canonical validated form).
    again = client.post(
        "/v1/jobs",
        json={**BODY, "restarts": 1, "algorithm": "auto"},
        headers={"Idempotency-Key": "k-1"},
    )
    assert again.status_code == 202 and again.headers["idempotent-replayed"] == "true"
    assert again.json()["id"] == first.json()["id"]
    assert jobs_in(db) == before + 1
    assert len(sent) == 1  # one restart, sent once
    # Without a key every submit is a new job, as before.
    client.post("/v1/jobs", json=BODY)
    assert jobs_in(db) == before + 2


def test_same_key_other_body_is_409(client: TestClient, db: Any) -> None:
    first = client.post("/v1/jobs", json=BODY, headers={"Idempotency-Key": "k-2"})
    resp = client.post("/v1/jobs", json={**BODY, "restarts": 2}, headers={"Idempotency-Key": "k-2"})
    assert resp.status_code == 409
    assert (
        "Idempotency-Key" in resp.json()["detail"] and first.json()["id"] in resp.json()["detail"]
    )


def test_keys_are_per_principal_and_expire(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(
        idempotency, "_last_sweep", float("inf")
    )  # no lazy sweep until the forced one
    alice, bob = (
        keys.create_key(db, scope="submit", name="a").key,
        keys.create_key(db, scope="submit", name="b").key,
    )
    a = keyed.post(
        "/v1/jobs",
        json=BODY,
        headers={"Authorization": f"Bearer {alice}", "Idempotency-Key": "same"},
    )
    b = keyed.post(
        "/v1/jobs", json=BODY, headers={"Authorization": f"Bearer {bob}", "Idempotency-Key": "same"}
    )
    assert a.status_code == b.status_code == 202 and a.json()["id"] != b.json()["id"]
    # Past 24 h the key is free again: a new job, and the sweep deletes what expired.
    db.execute(update(IdempotencyKey).values(expires_at=utcnow() - timedelta(seconds=1)))
    again = keyed.post(
        "/v1/jobs",
        json=BODY,
        headers={"Authorization": f"Bearer {alice}", "Idempotency-Key": "same"},
    )
    assert again.status_code == 202 and again.json()["id"] != a.json()["id"]
    assert (
        idempotency.sweep(db, force=True) == 1
    )  # bob's; alice's stale one went when she reused it
    assert (
        db.scalar(select(IdempotencyKey.job_id).where(IdempotencyKey.key == "same"))
        == again.json()["id"]
    )


def test_a_key_that_is_not_a_token_is_422(client: TestClient) -> None:
    for bad in ("has space", "x" * 256, ""):
        resp = client.post("/v1/jobs", json=BODY, headers={"Idempotency-Key": bad})
        assert resp.status_code == 422, bad
        assert (
            "Idempotency-Key" in resp.json()["message"]
            or "idempotency-key" in resp.json()["message"].lower()
        )


def test_the_loser_of_a_race_answers_the_winners_job(
    client: TestClient, db: Any, sent: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two requests with one key both looked and found nothing: the unique key lets one insert,
    the other rolls back its job and answers the winner's."""
    winner = client.post("/v1/jobs", json=BODY, headers={"Idempotency-Key": "race"}).json()
    before, real_live, looks = jobs_in(db), idempotency._live, []

    def live(*args: Any) -> Any:
        looks.append(args)
        return (
            None if len(looks) == 1 else real_live(*args)
        )  # the first look came before the winner's commit

    monkeypatch.setattr(idempotency, "_live", live)
    loser = client.post("/v1/jobs", json=BODY, headers={"Idempotency-Key": "race"})
    assert loser.status_code == 202 and loser.json()["id"] == winner["id"]
    assert loser.headers["idempotent-replayed"] == "true"
    assert jobs_in(db) == before and len(sent) == 1 and len(looks) == 2


# --- recommendations take a job's body -----------------------------------------------------------


def test_recommendations_accept_a_job_body_and_say_what_they_ignored(client: TestClient) -> None:
    body = {**BODY, "restarts": 2, "seed": 3, "hyperparameters": {"lr": 0.001}}
    resp = client.post("/v1/recommendations", json=body)
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert out["ignored"] == ["restarts", "seed"] and out["user_overrides"] == ["lr"]
    # The budget bears on the answer now: a cap on the budget it proposes, with its reasons.
    assert out["budget"]["cap"] == 1000 and out["budget"]["why"] and out["why"]["budget"]
    assert (
        client.post("/v1/recommendations", json={"preset": "formation-5"}).json()["ignored"] == []
    )
    # What it accepts is still checked as a job's would be.
    assert (
        client.post("/v1/recommendations", json={**BODY, "budget": {"env_steps": 5}}).status_code
        == 422
    )
    # and so are the service's caps on a job (COGRL_MAX_ENV_STEPS), found by schemathesis.
    over = client.post("/v1/recommendations", json={**BODY, "budget": {"env_steps": 10**9}})
    assert over.status_code == 422 and "budget" in over.text


def test_the_client_sends_warm_start_as_the_api_reads_it(api: Client) -> None:
    """ "auto" and "never" as they are, a policy id as {"policy": id}: an unknown one is refused
    on the field, which shows it arrived in the body's shape."""
    assert api.recommend(preset="formation-5", warm_start="never")["warm_start_mode"] == "never"
    assert api.recommend(preset="formation-5", warm_start="auto")["warm_start_mode"] == "auto"
    with pytest.raises(ValidationError) as bad:
        api.submit(BODY, warm_start="f" * 32)
    assert "warm_start" in str(bad.value.detail) and "no policy" in str(bad.value.detail)


# --- targets and budgets: the client, `cogrl submit` and its bar ---------------------------------


def test_the_client_sends_a_target_as_the_api_reads_it(api: Client) -> None:
    """A percent as {"success_rate": ...}, "none" as it is; no env_steps: no budget sent, and the
    library proposes one."""
    rec = api.recommend(preset="formation-5", target=80)
    assert rec["target"]["success_rate"] == 80 and rec["target"]["source"] == "user"
    assert api.recommend(preset="formation-5", target="none")["target"] is None
    job = api.submit(preset="formation-5", target={"success_rate": 90, "patience": 6})
    assert job["target"]["patience"] == 6 and job["progress"]["target_success_rate"] == 90
    proposal = job["selection"]["budget"]
    assert proposal["source"] in ("case", "size") and job["budget"]["env_steps"] == proposal["cap"]
    with pytest.raises(ValidationError) as bad:
        api.submit(preset="formation-5", target=150)
    assert "target" in str(bad.value.detail)


@pytest.fixture
def cli_on(api: Client, monkeypatch: pytest.MonkeyPatch) -> CliRunner:
    """`cogrl` with its client on the in-process app, printing wide enough for its tables."""
    monkeypatch.setattr(
        "worker.cli_api._client",
        lambda url, key: Client(url, transport=api._http._transport, max_retries=1),
    )
    monkeypatch.setattr("worker.cli_api.console", Console(width=200, highlight=False))
    return CliRunner()


def submitted(db: Any, output: str) -> Job:
    job_id = re.search(r"job ([0-9a-f]{32}) queued", output)
    assert job_id, output
    job = db.get(Job, job_id.group(1))
    assert job is not None
    return job


def test_the_cli_submits_without_a_budget_and_with_a_target(cli_on: CliRunner, db: Any) -> None:
    from worker.cli import cli

    base = ["submit", "--preset", "formation-5", "--no-wait", "--api", "http://testserver"]
    out = cli_on.invoke(cli, base)
    assert out.exit_code == 0, out.output
    job = submitted(db, out.output)
    proposal = job.selection["budget"]
    assert proposal["source"] in ("case", "size") and job.budget_env_steps == proposal["cap"]
    assert job.target == {"success_rate": 95.0, "confirm_episodes": 30, "patience": 4}
    assert "target 95 % (the default)" in out.output
    assert f"cap {proposal['cap']:,} ({proposal['source']}: {proposal['why']})" in out.output

    out = cli_on.invoke(cli, [*base, "--target", "80"])
    assert out.exit_code == 0, out.output
    assert submitted(db, out.output).target["success_rate"] == 80.0
    out = cli_on.invoke(cli, [*base, "--target", "none", "--env-steps", "3000"])
    job = submitted(db, out.output)
    assert job.target is None and job.budget_env_steps == 3000
    assert "no target: trains to the cap; budget 3,000 env steps per restart" in out.output

    out = cli_on.invoke(cli, [*base, "--target", "most"])
    assert out.exit_code == 2 and "--target" in out.output
    out = cli_on.invoke(cli, [*base, "--target", "150"])
    assert out.exit_code == 1 and "422" in out.output and "success_rate" in out.output


def test_the_cli_speaks_json_and_follows_a_job(cli_on: CliRunner, db: Any) -> None:
    """--version; --json on submit --no-wait and on the listings (the API's answer, as it came);
    status and cancel of the job it submitted."""
    from importlib import metadata

    from worker.cli import cli

    api = ["--api", "http://testserver"]
    out = cli_on.invoke(cli, ["--version"])
    assert out.exit_code == 0 and out.output.strip() == f"cogrl {metadata.version('cogrl')}"
    out = cli_on.invoke(cli, ["submit", "--preset", "formation-5", "--no-wait", "--json", *api])
    assert out.exit_code == 0, out.output
    job = json.loads(out.output)
    assert job["status"] == "queued" and db.get(Job, job["id"]) is not None
    listed = json.loads(cli_on.invoke(cli, ["jobs", "--json", *api]).output)
    assert job["id"] in [j["id"] for j in listed["items"]] and "total" in listed
    assert "items" in json.loads(cli_on.invoke(cli, ["cases", "--json", *api]).output)
    out = cli_on.invoke(cli, ["status", job["id"], *api])
    assert out.exit_code == 0 and f"job {job['id']}: queued" in out.output, out.output
    assert (
        json.loads(cli_on.invoke(cli, ["status", job["id"], "--json", *api]).output)["id"]
        == (job["id"])
    )
    out = cli_on.invoke(cli, ["cancel", job["id"], *api])
    assert out.exit_code == 0 and f"job {job['id']}: cancelled" in out.output, out.output
    cancelled = json.loads(cli_on.invoke(cli, ["cancel", job["id"], "--json", *api]).output)
    assert cancelled["status"] == "cancelled"
    gpu = cli_on.invoke(cli, ["submit", "--preset", "formation-5", "--device", "gpu", *api])
    assert gpu.exit_code == 1 and "422" in gpu.output and "device" in gpu.output, gpu.output
    missing = cli_on.invoke(cli, ["status", "0" * 32, *api])
    assert missing.exit_code == 1 and "404" in missing.output and "not found" in missing.output


def test_the_cli_bar_shows_success_against_the_target_and_the_time_left(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import worker.cli as cli_module
    import worker.cli_api as api_module

    def state(status: str, **progress: Any) -> dict[str, Any]:
        return {
            "id": "a" * 32,
            "status": status,
            "error": None,
            "selection": {"algorithm": "crl_cbam", "source": "default", "reason": "defaults"},
            "budget": {"env_steps": 48000, "schedule_env_steps": 32000},
            "target": {"success_rate": 95.0},
            "progress": {"fraction": 0.0, "target_success_rate": 95.0, **progress},
            "result": None,
        }

    restart = {"mean_steps": 50.0, "mean_reward": -0.2, "collisions": 0.0, "policy_id": "p" * 32}
    done = state("succeeded", fraction=0.56, best_success_rate=96.7, eta_s=0.0)
    done["result"] = {
        "restarts": [
            {
                **restart,
                "restart": 0,
                "success_rate": 96.7,
                "stop": {"reason": "target_met", "env_steps": 24000, "target": 95.0},
            },
            {
                **restart,
                "restart": 1,
                "success_rate": 90.0,
                "stop": {"reason": "plateau", "env_steps": 30000},
            },
        ],
        "case": {"id": "c" * 32, "outcome": "first", "reason": "first result"},
    }
    transport, seen = scripted(
        httpx.Response(202, json=state("queued")),
        httpx.Response(200, json=state("queued")),
        httpx.Response(
            200, json=state("running", fraction=0.25, best_success_rate=78.0, eta_s=200.4)
        ),
        httpx.Response(200, json=done),
    )
    monkeypatch.setattr(
        api_module, "_client", lambda url, key: Client(url, transport=transport, max_retries=0)
    )
    monkeypatch.setattr(api_module, "console", Console(width=200, highlight=False))
    lines: list[str] = []  # the bar's description at every poll
    real = api_module.progress_line

    def recorded(job: Any) -> str:
        lines.append(real(job))
        return lines[-1]

    monkeypatch.setattr(api_module, "progress_line", recorded)

    out = CliRunner().invoke(
        cli_module.cli, ["submit", "--preset", "formation-5", "--poll", "0", "--api", "http://x"]
    )
    assert out.exit_code == 0, out.output
    assert json.loads(seen[0].content) == {
        "preset": "formation-5",
        "algorithm": "auto",
        "restarts": 1,
    }
    assert lines == [
        "queued  target 95 %",
        "running  best 78 % of 95 % target  3 min 20 s left",
        "succeeded  best 96.7 % of 95 % target",
    ]
    assert "target met at 24,000" in out.output and "plateau at 30,000" in out.output
    assert "stop (env steps)" in out.output
    # Without a target the bar shows the latest success, as it did before targets.
    plain = state("running", target_success_rate=None, latest_evaluation={"success_rate": 61.0})
    assert real(plain) == "running  success 61%"


# --- the client's errors and retries -------------------------------------------------------------


def test_client_errors_are_typed_with_the_apis_detail(api: Client) -> None:
    with pytest.raises(NotFound) as nf:
        api.get_job("0" * 32)
    assert nf.value.status == 404 and "not found" in nf.value.message
    with pytest.raises(ValidationError) as bad:
        api.submit(task={"kind": "formation", "n_agents": 5000}, env_steps=1000)
    assert bad.value.status == 422 and "task.n_agents" in bad.value.fields
    api.submit(BODY, idempotency_key="c-1")
    with pytest.raises(Conflict) as conflict:
        api.submit(BODY, restarts=2, idempotency_key="c-1")
    assert "another body" in str(conflict.value)
    assert isinstance(conflict.value, ApiError)


def test_client_on_the_in_process_api(api: Client, db: Any, sent: list[str]) -> None:
    job = api.submit(preset="formation-5", env_steps=500, hyperparameters=TINY_HP)
    assert job["status"] == "queued" and job["budget"]["env_steps"] == 500
    assert api.get_job(job["id"])["id"] == job["id"]
    assert job["id"] in [j["id"] for j in api.list_jobs(limit=5)["items"]]
    assert job["id"] in [j["id"] for j in api.iter_jobs(status="queued", page_size=1)]
    assert api.curves(job["id"])["restarts"] == [{"restart": 0, "curve": []}]
    seen: list[str] = []
    with pytest.raises(WaitTimeout) as waited:
        api.wait(job["id"], timeout=0, progress=lambda j: seen.append(j["status"]))
    assert seen == ["queued"] and waited.value.last["status"] == "queued"
    assert api.cancel(job["id"])["status"] == "cancelled"
    assert api.wait(job)["status"] == "cancelled"
    rec = api.recommend(BODY)
    assert rec["algorithm"] and rec["ignored"] == [] and rec["budget"]["cap"] == 1000
    assert {a["name"] for a in api.algorithms()} >= {"crl_cbam", "maddpg"}
    assert "formation-5" in {p["name"] for p in api.presets()}
    assert api.list_cases()["total"] >= 0 and api.list_cycles()["total"] >= 0
    with pytest.raises(NotFound):
        api.get_policy("f" * 32)
    with pytest.raises(NotFound):
        api.get_case("nope")


def test_client_needs_a_key_where_the_api_does(keyed: TestClient, db: Any) -> None:
    anon = Client("https://testserver", transport=keyed._transport)
    with pytest.raises(Unauthorized):
        anon.list_jobs()
    reader = Client(
        "https://testserver", keys.create_key(db, scope="read").key, transport=keyed._transport
    )
    assert reader.list_jobs()["total"] >= 0


def scripted(*answers: Any) -> tuple[httpx.MockTransport, list[httpx.Request]]:
    """A transport answering each request with the next item: a Response, or an exception to raise."""
    seen: list[httpx.Request] = []
    queue = list(answers)

    def handler(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        item = queue.pop(0)
        if isinstance(item, Exception):
            raise item
        return item

    return httpx.MockTransport(handler), seen


def test_429_and_503_are_retried_with_backoff_and_retry_after() -> None:
    ok = httpx.Response(200, json={"items": [], "total": 0, "limit": 20, "offset": 0})
    transport, seen = scripted(
        httpx.Response(429, headers={"Retry-After": "7"}, json={"detail": "slow down"}),
        httpx.Response(503, json={"detail": "busy"}),
        ok,
    )
    c = Client("http://x", transport=transport, backoff_s=0.5)
    slept: list[float] = []
    c._sleep = slept.append
    assert c.list_jobs()["total"] == 0
    assert (
        len(seen) == 3 and slept[0] == 7.0 and 0.25 <= slept[1] <= 1.0
    )  # Retry-After, then backoff 2**1 * 0.5 jittered
    # Bounded: past max_retries the typed error, carrying Retry-After.
    transport, seen = scripted(
        *[httpx.Response(429, headers={"Retry-After": "1"}, json={"detail": "limit"})] * 3
    )
    c = Client("http://x", transport=transport, max_retries=2)
    c._sleep = lambda s: None
    with pytest.raises(RateLimited) as exc:
        c.list_jobs()
    assert len(seen) == 3 and exc.value.retry_after == 1.0 and "limit" in exc.value.message
    transport, _ = scripted(*[httpx.Response(503, json={"detail": "db away"})] * 2)
    c = Client("http://x", transport=transport, max_retries=1)
    c._sleep = lambda s: None
    with pytest.raises(Unavailable):
        c.readyz()


def test_lost_connections_are_retried_only_where_repeating_is_harmless() -> None:
    job = {"id": "a" * 32, "status": "queued"}
    transport, seen = scripted(
        httpx.ReadError("reset"), httpx.ReadTimeout("slow"), httpx.Response(202, json=job)
    )
    c = Client("http://x", transport=transport, timeout=3.0)
    c._sleep = lambda s: None
    assert c.submit(BODY)["id"] == job["id"]
    keys_sent = {r.headers["Idempotency-Key"] for r in seen}
    assert len(seen) == 3 and len(keys_sent) == 1  # one uuid4 for the call, on every retry
    assert c.timeout.read == 3.0
    # Starting a self-learning cycle is not repeatable: no retry after a lost answer.
    transport, seen = scripted(httpx.ReadError("reset"))
    c = Client("http://x", transport=transport)
    with pytest.raises(ConnectionFailed) as exc:
        c.start_cycle(cases=1)
    assert len(seen) == 1 and isinstance(exc.value.__cause__, httpx.ReadError)


# --- against a live API and worker ------------------------------------------------------------


class DropFirstResponse(httpx.BaseTransport):
    """Lets the first POST /v1/jobs reach the server and be answered, then loses the answer."""

    def __init__(self) -> None:
        self.inner, self.dropped, self.posts = httpx.HTTPTransport(), 0, []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.method == "POST" and request.url.path == "/v1/jobs":
            self.posts.append(request.headers.get("Idempotency-Key"))
            if not self.dropped:
                self.dropped += 1
                response.read()
                response.close()
                raise httpx.ReadError(
                    "connection reset while reading the answer (injected)", request=request
                )
        return response

    def close(self) -> None:
        self.inner.close()


def live_job(**extra: Any) -> dict[str, Any]:
    body = {
        "task": {"kind": "formation", "n_agents": 5, "n_landmarks": 1},
        "environment": {"map_size": 3.0, "n_obstacles": 0, "seed": 0},
        "hyperparameters": TINY_HP,
        "budget": {"env_steps": 300},
        "restarts": 1,
        "eval_episodes": 2,
    }
    body.update(extra)
    return body


@pytest.mark.e2e
def test_a_dropped_answer_is_retried_into_one_job(stack: Stack) -> None:
    transport = DropFirstResponse()
    with Client(stack.url, transport=transport, backoff_s=0.05) as api:
        before = api.list_jobs()["total"]
        job = api.submit(live_job(seed=101))
        assert (
            transport.dropped == 1 and len(transport.posts) == 2 and len(set(transport.posts)) == 1
        )
        after = api.list_jobs(limit=200)
        assert after["total"] == before + 1
        assert [j["id"] for j in after["items"] if j["seed"] == 101] == [job["id"]]
        api.cancel(job["id"])


@pytest.mark.e2e
def test_concurrent_submits_with_one_key_make_one_job(stack: Stack) -> None:
    ids: list[str] = []
    barrier = threading.Barrier(6)

    def submit() -> None:
        with Client(stack.url) as api:
            barrier.wait()
            ids.append(api.submit(live_job(seed=202), idempotency_key="one-key-many-hands")["id"])

    threads = [threading.Thread(target=submit) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(ids) == 6 and len(set(ids)) == 1
    with Client(stack.url) as api:
        assert [j["id"] for j in api.list_jobs(limit=200)["items"] if j["seed"] == 202] == ids[:1]
        api.cancel(ids[0])


@pytest.mark.e2e
def test_the_whole_loop_with_the_client_and_the_cli(stack: Stack, tmp_path: Any) -> None:
    from worker.cli import cli

    with Client(stack.url, timeout=httpx.Timeout(30.0, connect=5.0)) as api:
        job = api.submit(live_job(seed=303))
        seen: list[tuple[str, float]] = []
        done = api.wait(
            job["id"],
            timeout=240,
            poll_s=0.3,
            progress=lambda j: seen.append((j["status"], j["progress"]["fraction"])),
        )
        assert done["status"] == "succeeded", (done["error"], stack.log("worker")[-2000:])
        assert seen[-1] == ("succeeded", 1.0) and {s for s, _ in seen} >= {"succeeded"}
        assert api.curves(job["id"])["restarts"][0]["curve"]
        policy_id = done["result"]["policy_id"]
        assert api.get_policy(policy_id)["job_id"] == job["id"]
        blob = api.download_checkpoint(policy_id, tmp_path / "policy.pt")
        assert len(blob) > 1000 and (tmp_path / "policy.pt").read_bytes() == blob
        case = api.get_case(done["result"]["case"]["id"])
        assert job["id"] in [r["job_id"] for r in api.case_results(case["id"])]

        # The README's loop: export to ONNX, run it with onnxruntime on the PettingZoo env; the
        # server's act answers the same actions for the same observations.
        import numpy as np
        import onnxruntime as ort

        from sim.pettingzoo_env import parallel_env

        api.export(policy_id, format="onnx", to=tmp_path / "policy.onnx")
        model = ort.InferenceSession(str(tmp_path / "policy.onnx"))
        env = parallel_env("formation-5", n_obstacles=0)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            grid = np.stack([obs[a]["grid"] for a in env.agents])[None]
            vec = np.stack([obs[a]["vec"] for a in env.agents])[None]
            adj = np.stack([obs[a]["adj"] for a in env.agents])[None].astype(bool)
            scores = model.run(None, {"grid": grid, "vec": vec, "adj": adj})[0]
            assert scores.shape == (1, 5, 5)
            served = api.act(policy_id, obs, values=True)
            assert served["actions"] == scores.argmax(-1).tolist()
            assert np.allclose(served["values"], scores, atol=1e-5)
            obs, *_ = env.step({a: int(scores[0, i].argmax()) for i, a in enumerate(env.agents)})

    # The CLI's `jobs` and `submit` go through the client.
    runner = CliRunner()
    out = runner.invoke(cli, ["jobs", "--api", stack.url, "--limit", "5"])
    assert out.exit_code == 0 and "job(s)" in out.output and "succeeded" in out.output, out.output
    (tmp_path / "body.json").write_text(json.dumps(live_job(seed=304)))
    out = runner.invoke(
        cli, ["submit", "--file", str(tmp_path / "body.json"), "--no-wait", "--api", stack.url]
    )
    assert out.exit_code == 0 and "queued" in out.output, out.output
    out = runner.invoke(
        cli, ["submit", "--preset", "formation-5", "--env-steps", "5", "--api", stack.url]
    )
    assert out.exit_code == 1 and "422" in out.output and "budget.env_steps" in out.output, (
        out.output
    )
    with Client(stack.url) as api:
        for j in api.list_jobs(status="queued")["items"]:
            api.cancel(j["id"])


@pytest.mark.e2e
def test_urllib_reads_the_413_of_a_body_over_the_cap(stack: Stack) -> None:
    cap = get_settings().max_body_bytes
    for size in (cap + 1, 4 * cap, 14 * cap):  # the last one got a reset before the drain
        body = json.dumps({"preset": "formation-5", "pad": "x" * size}).encode()
        for _ in range(3):
            req = urllib.request.Request(
                f"{stack.url}/v1/jobs",
                data=body,
                method="POST",
                headers={"Content-Type": "application/json"},
            )
            with pytest.raises(urllib.error.HTTPError) as exc:
                urllib.request.urlopen(req, timeout=30)
            assert exc.value.code == 413, size
            assert "COGRL_MAX_BODY_BYTES" in json.loads(exc.value.read())["detail"]
    # The server is still well after it.
    assert httpx.get(f"{stack.url}/healthz", timeout=5).status_code == 200


def test_export_waits_out_a_202_and_act_sends_the_apis_body(tmp_path: Any) -> None:
    import numpy as np

    transport, seen = scripted(
        httpx.Response(
            202,
            headers={"Retry-After": "2"},
            json={"detail": "a worker is writing its onnx file now"},
        ),
        httpx.Response(200, content=b"ONNX", headers={"content-type": "application/octet-stream"}),
        httpx.Response(
            409, headers={"Retry-After": "2"}, json={"detail": "the ONNX file is being made"}
        ),
        httpx.Response(200, json={"actions": [[0, 4]], "values": [[[0.1] * 5] * 2]}),
        httpx.Response(422, json={"detail": "policy p cannot be exported: maddpg fixes n"}),
    )
    c = Client("http://x", transport=transport)
    slept: list[float] = []
    c._sleep = slept.append
    assert (
        c.export("p" * 32, "onnx", to=tmp_path / "p.onnx")
        == b"ONNX"
        == (tmp_path / "p.onnx").read_bytes()
    )
    assert (
        seen[0].url.path.endswith("/export")
        and seen[0].url.params["format"] == "onnx"
        and slept == [2.0]
    )
    obs = {
        f"agent_{i}": {
            "grid": np.zeros((1, 2, 2), np.float32),
            "vec": np.ones(3, np.float32),
            "adj": np.array([1, 1], np.int8),
        }
        for i in range(2)
    }
    out = c.act("p" * 32, obs, values=True)
    assert out["actions"] == [[0, 4]] and slept == [2.0, 2.0]
    body = json.loads(seen[3].content)
    assert body == {
        "return_values": True,
        "observations": [
            {a: {"grid": [[[0.0, 0.0], [0.0, 0.0]]], "vec": [1.0] * 3, "adj": [1, 1]} for a in obs}
        ],
    }
    with pytest.raises(ValidationError) as exc:
        c.export("p" * 32, "torchscript")
    assert "cannot be exported" in exc.value.message
