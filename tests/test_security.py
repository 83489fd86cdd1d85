"""Keys, scopes, ownership, the session cookie, rate limits and the production profile's refusals.

In process against the real PostgreSQL test database (and the real Redis for the shared limiter).
"""

from __future__ import annotations

import hashlib
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from typer.testing import CliRunner

from app.auth import keys
from app.models import ApiKey, Artifact, Cycle, Job, PolicyRecord, Run
from app.settings import DEFAULT_SECRET, Settings, get_settings
from tests.conftest import REDIS_URL

BODY: dict[str, Any] = {"preset": "formation-5", "budget": {"env_steps": 1000}}


def key(db: Any, scope: str) -> str:
    issued = keys.create_key(db, scope=scope, name=f"test {scope}")
    return issued.key


def auth(k: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {k}"}


def test_a_key_is_prefixed_shown_once_and_stored_as_a_hash(db: Any) -> None:
    issued = keys.create_key(db, scope="read")
    assert issued.key.startswith("cgrl_" + issued.id + "_") and len(issued.key) > 60
    row = db.get(ApiKey, issued.id)
    stored = [getattr(row, c) for c in ("id", "name", "scope", "hash")]
    assert issued.key not in stored and row.hash == keys.digest(issued.key)
    assert keys.authenticate(db, issued.key).id == issued.id
    assert keys.authenticate(db, issued.key[:-1] + ("A" if issued.key[-1] != "A" else "B")) is None
    assert keys.authenticate(db, "cgrl_" + "0" * 16 + "_x") is None
    assert keys.revoke_key(db, issued.id) and keys.authenticate(db, issued.key) is None


def test_every_route_but_healthz_needs_a_key(keyed: TestClient) -> None:
    assert keyed.get("/healthz").status_code == 200
    paths = keyed.app.openapi()["paths"]
    routes = [(m.upper(), p) for p, ops in paths.items() for m in ops] + [
        ("GET", "/openapi.json"),
        ("GET", "/docs"),
    ]
    checked = 0
    for method, path in routes:
        if path == "/healthz" or (path, method) in (
            ("/v1/session", "DELETE"),
            ("/v1/session", "POST"),
        ):
            continue
        url = (
            path.replace("{job_id}", "0" * 32)
            .replace("{case_id}", "0" * 32)
            .replace("{policy_id}", "0" * 32)
        )
        resp = keyed.request(method, url, json=BODY if method == "POST" else None)
        assert resp.status_code in (401, 422), (
            method,
            path,
            resp.status_code,
        )  # a bad body may be refused first
        if resp.status_code == 401:
            assert resp.headers["www-authenticate"] == "Bearer"
            checked += 1
    assert checked >= 12
    assert keyed.get("/v1/jobs", headers=auth("cgrl_" + "0" * 16 + "_nope")).status_code == 401
    assert keyed.get("/v1/jobs", headers={"Authorization": "Basic eDp5"}).status_code == 401


def test_scopes_and_ownership(keyed: TestClient, db: Any) -> None:
    reader, alice, bob, admin = (
        key(db, "read"),
        key(db, "submit"),
        key(db, "submit"),
        key(db, "admin"),
    )
    assert keyed.post("/v1/jobs", json=BODY, headers=auth(reader)).status_code == 403
    assert "submit" in keyed.post("/v1/jobs", json=BODY, headers=auth(reader)).json()["detail"]
    resp = keyed.post("/v1/jobs", json=BODY, headers=auth(alice))
    assert resp.status_code == 202, resp.text
    job_id = resp.json()["id"]
    assert db.get(Job, job_id).owner == keys.key_id_of(alice)
    # The run was not sent (no broker here): it waits in the database, still queued.
    assert {r.status for r in db.scalars(select(Run).where(Run.job_id == job_id))} == {"queued"}

    for who, seen in ((alice, True), (bob, False), (reader, False), (admin, True)):
        assert keyed.get(f"/v1/jobs/{job_id}", headers=auth(who)).status_code == (
            200 if seen else 404
        )
        assert keyed.get(f"/v1/jobs/{job_id}/curves", headers=auth(who)).status_code == (
            200 if seen else 404
        )
        listed = [
            j["id"]
            for j in keyed.get("/v1/jobs", params={"limit": 200}, headers=auth(who)).json()["items"]
        ]
        assert (job_id in listed) == seen
    assert keyed.post(f"/v1/jobs/{job_id}/cancel", headers=auth(bob)).status_code == 404
    assert not db.get(Job, job_id).cancel_requested

    # A policy of alice's job is hers (and the admin's) to read and download.
    run = db.scalars(select(Run).where(Run.job_id == job_id)).first()
    art = Artifact(
        kind="policy",
        media_type="application/octet-stream",
        filename="p.pt",
        size=3,
        sha256=hashlib.sha256(b"abc").hexdigest(),
        content=b"abc",
        job_id=job_id,
        run_id=run.id,
    )
    db.add(art)
    db.flush()
    policy = PolicyRecord(
        run_id=run.id,
        job_id=job_id,
        spec_id=db.get(Job, job_id).spec_id,
        algorithm="crl_cbam",
        hyperparameters={},
        metrics={},
        artifact_id=art.id,
    )
    db.add(policy)
    db.flush()
    db.add(
        Artifact(
            kind="picture",
            media_type="image/png",
            filename="t.png",
            size=3,
            sha256=hashlib.sha256(b"png").hexdigest(),
            content=b"png",
            job_id=job_id,
            run_id=run.id,
        )
    )
    db.flush()
    for who, code in ((alice, 200), (admin, 200), (bob, 404)):
        assert keyed.get(f"/v1/policies/{policy.id}", headers=auth(who)).status_code == code
        assert (
            keyed.get(f"/v1/policies/{policy.id}/checkpoint", headers=auth(who)).status_code == code
        )
        assert (
            keyed.get(f"/v1/policies/{policy.id}/trajectory.png", headers=auth(who)).status_code
            == code
        )
    assert keyed.get(f"/v1/policies/{policy.id}/checkpoint", headers=auth(alice)).content == b"abc"

    assert (
        keyed.post(f"/v1/jobs/{job_id}/cancel", headers=auth(alice)).json()["status"] == "cancelled"
    )


def test_traversal_and_odd_ids_are_404(keyed: TestClient, db: Any) -> None:
    k = key(db, "admin")
    for ident in (
        "..%2F..%2Fetc%2Fpasswd",
        "%2e%2e",
        "%00",
        "a" * 5000,
        "0" * 31 + "G",
        "ABCDEF" * 6,
    ):
        for path in (
            "/v1/jobs/{}",
            "/v1/jobs/{}/curves",
            "/v1/cases/{}",
            "/v1/policies/{}",
            "/v1/policies/{}/checkpoint",
            "/v1/policies/{}/episode",
            "/v1/policies/{}/trajectory.png",
        ):
            resp = keyed.get(path.format(ident), headers=auth(k))
            assert resp.status_code == 404, (path, ident, resp.status_code)


@pytest.mark.parametrize(
    "params",
    [
        {"limit": "NaN"},
        {"limit": "inf"},
        {"offset": "-1"},
        {"offset": "1e400"},
        {"status": "x" * 100},
        {"status": "\x00"},
    ],
)
def test_query_bounds(keyed: TestClient, db: Any, params: dict[str, str]) -> None:
    resp = keyed.get("/v1/jobs", params=params, headers=auth(key(db, "read")))
    assert resp.status_code == 422, resp.text
    assert next(iter(params)) in resp.json()["message"]


def test_session_cookie_for_the_dashboard(keyed: TestClient, db: Any) -> None:
    k = key(db, "submit")
    assert keyed.post("/v1/session", json={"key": "cgrl_" + "1" * 16 + "_bad"}).status_code == 401
    resp = keyed.post("/v1/session", json={"key": k})
    assert resp.status_code == 200 and resp.json()["scope"] == "submit"
    cookie = resp.headers["set-cookie"].lower()
    assert "httponly" in cookie and "secure" in cookie and "samesite=strict" in cookie
    assert k not in resp.headers["set-cookie"]  # the cookie carries a signed handle, not the key
    assert keyed.get("/v1/session").json()["key_id"] == keys.key_id_of(k)
    job = keyed.post("/v1/jobs", json=BODY, headers={"X-Cogrl-Csrf": "1"})
    assert job.status_code == 202
    # A cookie-authenticated write without the header (what a cross-site form would send) is refused.
    assert keyed.post(f"/v1/jobs/{job.json()['id']}/cancel").status_code == 403
    assert (
        keyed.post(
            f"/v1/jobs/{job.json()['id']}/cancel", headers={"Origin": "https://testserver"}
        ).status_code
        == 200
    )
    # A tampered cookie, and the cookie of a revoked key, are refused.
    token = keyed.cookies.get("cogrl_session")
    keyed.cookies.set("cogrl_session", token[:-1] + ("0" if token[-1] != "0" else "1"))
    assert keyed.get("/v1/session").status_code == 401
    keyed.cookies.set("cogrl_session", token)
    assert keyed.get("/v1/session").status_code == 200
    keys.revoke_key(db, keys.key_id_of(k))
    assert keyed.get("/v1/session").status_code == 401
    assert keyed.delete("/v1/session").status_code == 204


@pytest.mark.parametrize("backend", ["memory://", REDIS_URL])
def test_rate_limit_per_key(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch, backend: str
) -> None:
    monkeypatch.setenv("COGRL_RATE_LIMIT_PER_MINUTE", "5")
    monkeypatch.setenv("COGRL_RATE_LIMIT_URL", backend)
    get_settings.cache_clear()
    a, b = key(db, "read"), key(db, "read")
    codes = [keyed.get("/v1/presets", headers=auth(a)).status_code for _ in range(7)]
    assert codes[:5] == [200] * 5 and codes[5:] == [429, 429], codes
    resp = keyed.get("/v1/presets", headers=auth(a))
    assert resp.status_code == 429 and 1 <= int(resp.headers["retry-after"]) <= 60
    assert "5 requests a minute" in resp.json()["detail"]
    assert keyed.get("/v1/presets", headers=auth(b)).status_code == 200  # per key
    assert keyed.get("/healthz").status_code == 200  # liveness is never limited


def test_open_access_is_loopback_only(client: TestClient, db: Any) -> None:
    # The test profile runs open: local clients need no key, a key that is sent is still checked.
    assert client.get("/v1/jobs").status_code == 200
    assert client.get("/v1/jobs", headers=auth("cgrl_" + "0" * 16 + "_x")).status_code == 401
    from app.main import create_app

    with TestClient(create_app(), client=("198.51.100.2", 1234)) as remote:
        assert remote.get("/v1/presets").status_code == 401
    with pytest.raises(ValueError, match="refusing to bind 0.0.0.0"):
        Settings(host="0.0.0.0", auth="open")
    assert Settings(host="0.0.0.0", auth="keys").auth == "keys"


PROD = dict(
    profile="production",
    database_url="postgresql+psycopg://db/cogrl",
    broker_url="redis://r:6379/0",
    secret_key="s" * 40,
)


@pytest.mark.parametrize(
    "change,words",
    [
        ({"secret_key": DEFAULT_SECRET}, "default value"),
        ({"secret_key": "short"}, "at least 32"),
        ({"cors_origins": ["*"]}, "CORS"),
        ({"cors_origins": ["https://*.example.com"]}, "CORS"),
        ({"auth": "open"}, "COGRL_AUTH"),
        ({"database_url": "sqlite:///x.db"}, "SQLite"),
        ({"broker_url": "filesystem://"}, "filesystem"),
    ],
)
def test_production_refuses_to_start(change: dict[str, Any], words: str) -> None:
    with pytest.raises(ValueError, match=words):
        Settings(**{**PROD, **change})
    ok = Settings(**PROD)
    assert ok.auth == "keys"


def test_keys_cli_creates_lists_and_revokes(database: str) -> None:
    from worker.cli import cli

    runner = CliRunner()
    out = runner.invoke(cli, ["keys", "create", "--scope", "submit", "--name", "ci"])
    assert out.exit_code == 0, out.output
    secret = out.output.strip().splitlines()[-1]
    key_id = keys.key_id_of(secret)
    assert key_id and secret.startswith("cgrl_")
    listing = runner.invoke(cli, ["keys", "list"]).output
    assert key_id in listing and secret not in listing
    assert runner.invoke(cli, ["keys", "revoke", key_id]).exit_code == 0
    assert runner.invoke(cli, ["keys", "revoke", key_id]).exit_code == 1
    assert runner.invoke(cli, ["keys", "create", "--scope", "root"]).exit_code == 2


def test_a_session_cookie_with_a_non_ascii_digit_is_a_401(keyed: TestClient, db: Any) -> None:
    """'²'.isdigit() is True and int('²') raises: that was a 500 without a key."""
    for stamp in ("²", "¹²³", "9" * 20 + "²"):
        # Headers travel as latin-1: these are the bytes a client sends for "²" and its kin.
        cookie = f"cogrl_session={'a' * 16}.{stamp}.{'0' * 64}".encode("latin-1")
        assert keyed.get("/v1/session", headers={"cookie": cookie}).status_code == 401, stamp
        assert keyed.get("/v1/jobs", headers={"cookie": cookie}).status_code == 401, stamp


def test_act_agent_names_with_non_ascii_digits_are_names_not_numbers() -> None:
    from app.policies.inference import _agent_order

    assert _agent_order("agent_2") == (2, "agent")
    assert _agent_order("agent_²") == (1 << 30, "agent_²")


def test_logins_are_limited_per_client_not_for_everyone(
    keyed: TestClient, db: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One client's failed logins use up its own budget; another client still logs in."""
    monkeypatch.setenv("COGRL_RATE_LIMIT_PER_MINUTE", "3")
    monkeypatch.setenv("COGRL_RATE_LIMIT_URL", "memory://")
    get_settings.cache_clear()
    bad = {"key": "cgrl_" + "1" * 16 + "_bad"}
    codes = [keyed.post("/v1/session", json=bad).status_code for _ in range(6)]
    # (an earlier test in this minute may have spent part of this client's budget)
    assert set(codes) <= {401, 429} and codes[-1] == 429, codes
    with TestClient(
        keyed.app, base_url="https://testserver", client=("198.51.100.9", 40001)
    ) as other:
        assert other.post("/v1/session", json={"key": key(db, "read")}).status_code == 200


def test_open_mode_refuses_other_sites_and_rebound_names(client: TestClient, db: Any) -> None:
    """Open mode (the `make run` default): a page elsewhere cannot use the local user's browser.
    A bodiless cross-site POST would start a self-learning cycle; a hostile name resolved to
    127.0.0.1 (DNS rebinding) would read and write everything. Both are 403; curl, which sends
    neither header, and the dashboard's own pages go on working."""
    cycles = db.scalar(select(func.count()).select_from(Cycle))
    for headers in (
        {"Origin": "http://evil.example"},
        {"Origin": "null"},
        {"Sec-Fetch-Site": "cross-site"},
    ):
        resp = client.post("/v1/self-learning/runs", headers=headers)
        assert resp.status_code == 403, (headers, resp.text)
        assert "refused" in resp.json()["detail"]
    assert db.scalar(select(func.count()).select_from(Cycle)) == cycles  # none started
    for host in ("evil.example", "evil.example:8000", "127.0.0.1.evil.example"):
        resp = client.get("/v1/jobs", headers={"Host": host})
        assert resp.status_code == 403, (host, resp.text)
        assert "COGRL_ALLOWED_HOSTS" in resp.json()["detail"]
        page = client.get("/", headers={"Host": host})
        assert page.status_code == 403, host
    for host in ("127.0.0.1:8000", "localhost:8000", "[::1]:8000", "LOCALHOST"):
        assert client.get("/v1/jobs", headers={"Host": host}).status_code == 200, host
    # Our own pages' writes carry our own origin; curl carries none.
    own = client.post(
        "/v1/jobs/nope/cancel",
        headers={"Host": "127.0.0.1:8000", "Origin": "http://127.0.0.1:8000"},
    )
    assert own.status_code == 404
    assert client.post("/v1/jobs/nope/cancel").status_code == 404
    assert (
        client.post("/v1/jobs/nope/cancel", headers={"Sec-Fetch-Site": "same-origin"}).status_code
        == 404
    )
