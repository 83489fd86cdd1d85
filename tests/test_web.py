"""The dashboard's pages in process (TestClient): every page renders its key content from real
rows made by the service code, bad query parameters get a 4xx naming the parameter, and with
auth on a page without a session goes to the login page."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import delete

from app import jobs, keys
from app.cognition.library import bump
from app.models import Case, CaseEvent, CaseResult, Cycle, Job
from app.schemas import JobIn
from app.settings import get_settings
from worker.attention_maps import store_attention

METRICS = {
    "episodes": 5,
    "success_rate": 60.0,
    "mean_steps": 50.0,
    "mean_reward": -0.4,
    "collisions": 1.0,
    "final_distance": 0.2,
}


def curve(scale: float) -> list[dict[str, Any]]:
    return [
        {
            "env_steps": s,
            "updates": s // 10,
            "wall_s": 1.0,
            "episodes": 10,
            "success_rate": min(100.0, scale * s / 10),
            "mean_steps": 60.0,
            "mean_reward": -1 + s / 2000,
            "collisions": 0.0,
            "final_distance": 0.3,
        }
        for s in range(100, 1001, 100)
    ]


def attention_doc() -> bytes:
    grid = [[0.1 * ((r + c) % 10) for c in range(9)] for r in range(9)]
    view = {
        name: [[1.0 if (r, c) == (2, 3) else 0.0 for c in range(9)] for r in range(9)]
        for name in (
            "agents",
            "solids",
            "walls",
            "slots",
            "landmarks_coarse",
            "slots_coarse",
            "walls_coarse",
        )
    }
    return json.dumps(
        {
            "format": "cogrl-attention/1",
            "agent": 0,
            "seed": 2_000_000_000,
            "episode_steps": 80,
            "grid": 9,
            "channels": list(view),
            "steps": [{"t": t, "attention": grid, "view": view} for t in (0, 40, 79)],
        }
    ).encode()


def finished_job(
    db: Any,
    preset: str = "formation-5",
    restarts: int = 2,
    hp: dict[str, Any] | None = None,
    owner: str | None = None,
    attention: bool = True,
    success: float = 60.0,
) -> Job:
    """A job trained (in name) through the state machine: claimed, finished with metrics, curves,
    a policy, a picture and attention, then finalised into its case by the library's own rule."""
    job = jobs.create_job(
        db,
        JobIn(preset=preset, hyperparameters=hp, budget={"env_steps": 1000}, restarts=restarts),
        owner=owner,
    )
    for i, run in enumerate(list(job.runs)):
        assert jobs.claim_run(db, run.id, "w") is not None
        jobs.save_artifact(
            db,
            kind="picture",
            content=b"<svg xmlns='http://www.w3.org/2000/svg'></svg>",
            filename="t.svg",
            media_type="image/svg+xml",
            job_id=job.id,
            run_id=run.id,
        )
        if attention:
            store_attention(db, attention_doc(), job.id, run.id)
        jobs.finish_run(
            db,
            run,
            "succeeded",
            metrics={**METRICS, "success_rate": success + 10 * i},
            curve=curve(1 + i),
            policy_blob=b"weights",
            wall_s=3.0,
            env_steps=1000,
            worker="w",
        )
    db.flush()
    db.refresh(job)
    assert job.status == "succeeded", job.error
    return job


@pytest.fixture
def lib(db: Any) -> Any:
    """An empty library and no jobs, in the test's transaction."""
    for table in (CaseEvent, CaseResult, Cycle, Case):
        db.execute(delete(table))
    db.execute(delete(Job))
    bump(db)
    return db


@pytest.fixture
def web(client: TestClient, lib: Any, monkeypatch: pytest.MonkeyPatch) -> TestClient:
    monkeypatch.setattr("app.queue.dispatch", lambda run_id: False)
    return client


def test_library_page_lists_filters_sorts_and_charts(web: TestClient, lib: Any) -> None:
    a = finished_job(lib, "formation-5")
    b = finished_job(lib, "containment-8", success=20.0)
    page = web.get("/cases")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    html = page.text
    for case_id in (a.result["case"]["id"], b.result["case"]["id"]):
        assert f"/cases/{case_id}" in html
    assert "2 cases" in html and "<svg" in html and "success rate against team size" in html
    only = web.get("/cases", params={"kind": "containment"}).text
    assert b.result["case"]["id"] in only and a.result["case"]["id"] not in only
    # sorted by success rate ascending: the containment case (20 %) first
    ordered = web.get("/cases", params={"sort": "success", "order": "asc"}).text
    assert ordered.index(b.result["case"]["id"]) < ordered.index(a.result["case"]["id"])
    by_n = web.get("/cases", params={"n_min": 6, "n_max": 10}).text
    assert b.result["case"]["id"] in by_n and a.result["case"]["id"] not in by_n
    paged = web.get("/cases", params={"per_page": 1, "page": 2}).text
    assert "page 2 of 2" in paged and len(re.findall(r'<td><a href="/cases/', paged)) == 1
    assert web.get("/", follow_redirects=False).headers["location"] == "/cases"


@pytest.mark.parametrize(
    "path, params, field",
    [
        ("/cases", {"page": "0"}, "page"),
        ("/cases", {"per_page": "500"}, "per_page"),
        ("/cases", {"sort": "colour"}, "sort"),
        ("/cases", {"kind": "herding"}, "kind"),
        ("/cases", {"n_min": "x"}, "n_min"),
        ("/cases", {"algorithm": "nope"}, "algorithm"),
        ("/jobs", {"status": "sleeping"}, "status"),
        ("/jobs", {"page": "-1"}, "page"),
        ("/jobs/new", {"preset": "formation-99"}, "preset"),
        ("/self-learning", {"per_page": "0"}, "per_page"),
    ],
)
def test_bad_query_parameters_are_422_naming_the_field(
    web: TestClient, path: str, params: dict[str, str], field: str
) -> None:
    resp = web.get(path, params=params)
    assert resp.status_code == 422 and resp.headers["content-type"].startswith("text/html")
    assert re.search(rf"\b{field}\b: ", resp.text), resp.text[-800:]


def test_case_page_has_features_neighbours_history_curves_picture_and_attention(
    web: TestClient, lib: Any
) -> None:
    first = finished_job(lib, "formation-5")
    case_id = first.result["case"]["id"]
    # A challenger for the same case, and a neighbour (another team size).
    finished_job(lib, "formation-5", restarts=3, hp={"lr": 0.001}, success=90.0)
    other = finished_job(lib, "formation-10")
    html = web.get(f"/cases/{case_id}").text
    assert "Features f(e, x)" in html
    assert all(f'<td class="mono">{name}</td>' in html for name in lib.get(Case, case_id).features)
    assert f"/cases/{other.result['case']['id']}" in html  # a neighbour
    assert (
        'id="history"' in html
        and "first" in html
        and ("replaced" in html or "kept_incumbent" in html)
    )
    assert (
        "validation success rate over training" in html and 'class="band"' in html
    )  # band over restarts
    assert "/trajectory.svg" in html and "/checkpoint" in html
    assert html.count('<svg class="attention"') == 3 and "step 40" in html
    assert web.get(f"/cases/{'0' * 32}").status_code == 404


def test_attention_is_served_as_json_and_missing_attention_is_explained(
    web: TestClient, lib: Any
) -> None:
    job = finished_job(lib, "formation-5", restarts=1)
    pid = job.result["policy_id"]
    doc = web.get(f"/v1/policies/{pid}/attention")
    assert doc.status_code == 200 and doc.headers["content-type"] == "application/json"
    assert (
        doc.json()["format"] == "cogrl-attention/1"
        and len(doc.json()["steps"][0]["attention"]) == 9
    )
    assert web.get(f"/v1/policies/{pid}").json()["attention_url"] == f"/v1/policies/{pid}/attention"
    off = finished_job(lib, "formation-10", restarts=1, hp={"use_cbam": False}, attention=False)
    assert web.get(f"/v1/policies/{off.result['policy_id']}/attention").status_code == 404
    html = web.get(f"/jobs/{off.id}").text
    assert 'id="no-attention"' in html and "use_cbam: false" in html


def test_jobs_pages_show_progress_results_selection_and_downloads(
    web: TestClient, lib: Any
) -> None:
    done = finished_job(lib, "formation-5")
    queued = jobs.create_job(lib, JobIn(preset="formation-5", budget={"env_steps": 5000}))
    listing = web.get("/jobs").text
    assert f"/jobs/{done.id}" in listing and f"/jobs/{queued.id}" in listing
    assert 'role="progressbar"' in listing and f'data-cancel-job="{queued.id}"' in listing
    assert 'data-live="1"' in listing  # a job still open: the page keeps polling
    live = web.get("/jobs/live")
    assert (
        live.status_code == 200 and "<html" not in live.text and f"/jobs/{queued.id}" in live.text
    )
    assert "sleeping" not in web.get("/jobs", params={"status": "succeeded"}).text
    assert f"/jobs/{queued.id}" not in web.get("/jobs/live", params={"status": "succeeded"}).text
    page = web.get(f"/jobs/{done.id}").text
    assert "Selection: crl_cbam" in page and "source: default" in page
    assert 'id="restarts"' in page and "/episode" in page and "/checkpoint" in page
    assert (
        f"/cases/{done.result['case']['id']}" in page and "validation reward over training" in page
    )
    assert 'data-live="0"' in page  # finished: no polling
    # The second job of the same scenario recalls the case: the provenance table names it.
    again = jobs.create_job(lib, JobIn(preset="formation-5", budget={"env_steps": 1000}))
    page = web.get(f"/jobs/{again.id}").text
    assert 'id="selection-neighbours"' in page and f"/cases/{done.result['case']['id']}" in page
    assert 'data-live="1"' in web.get(f"/jobs/{again.id}/live").text
    assert web.get(f"/jobs/{'f' * 32}").status_code == 404


def test_new_job_algorithms_and_self_learning_pages(web: TestClient, lib: Any) -> None:
    from learn import registry

    form = web.get("/jobs/new", params={"preset": "containment-8"}).text
    assert (
        'id="job-form"' in form
        and '"containment-8"' in form
        and 'value="containment-8" selected' in form
    )
    for name in (
        "task.n_agents",
        "environment.map_size",
        "environment.communication_radius",
        "budget.env_steps",
        "restarts",
        "eval_episodes",
        "hyperparameters.lr",
    ):
        assert f'data-error-for="{name}"' in form, name
    algos = web.get("/algorithms").text
    for entry in (
        registry.ALGORITHMS.values()
    ):  # read from the registry: issue 4's algorithms appear by themselves
        assert f'id="algorithm-{entry.name}"' in algos
        for p in entry.space():
            assert f">{p['name']}<" in algos
    finished_job(lib, "formation-5")
    from app.cognition import self_learning

    cycle, _ = self_learning.start_cycle(
        lib, plan=self_learning.make_plan(None), trigger="api", actor="local"
    )
    sl = web.get("/self-learning").text
    assert f'id="cycle-{cycle.id}"' in sl and "Sampled" in sl and "Tried" in sl and "Kept" in sl
    assert 'id="cycle-form"' in sl  # the open local principal is an admin


@pytest.fixture
def keyed(monkeypatch: pytest.MonkeyPatch, lib: Any) -> Iterator[TestClient]:
    from app.db import get_session
    from app.main import create_app

    monkeypatch.setenv("COGRL_AUTH", "keys")
    monkeypatch.setattr("app.queue.dispatch", lambda run_id: False)
    get_settings.cache_clear()
    app = create_app()
    app.dependency_overrides[get_session] = lambda: (yield lib)
    with TestClient(app, base_url="https://testserver", client=("203.0.113.7", 40000)) as c:
        yield c
    get_settings.cache_clear()


def test_with_auth_on_pages_go_to_login_and_the_session_cookie_opens_them(
    keyed: TestClient, lib: Any
) -> None:
    for path in (
        "/",
        "/cases",
        "/cases/x",
        "/jobs",
        "/jobs/new",
        "/jobs/x",
        "/jobs/live",
        "/algorithms",
        "/self-learning",
    ):
        resp = keyed.get(
            path, params={"page": "1"} if path == "/jobs" else None, follow_redirects=False
        )
        assert resp.status_code == 303, path
        assert resp.headers["location"].startswith("/login?next=%2F"), resp.headers["location"]
    assert (
        "next=%2Fjobs%3Fpage%3D1"
        in keyed.get("/jobs?page=1", follow_redirects=False).headers["location"]
    )
    login = keyed.get("/login", params={"next": "/jobs"})
    assert (
        login.status_code == 200
        and 'id="login-form"' in login.text
        and 'data-next="/jobs"' in login.text
    )
    for elsewhere in ("https://evil.example", "//evil.example", "/\\evil.example"):
        assert 'data-next="/cases"' in keyed.get("/login", params={"next": elsewhere}).text, (
            elsewhere
        )
    assert keyed.get("/static/app.js").status_code == 200  # assets need no key

    reader = keys.create_key(lib, scope="read", name="reader").key
    mine = finished_job(lib, "formation-5", owner=None)
    assert keyed.post("/v1/session", json={"key": reader}).status_code == 200
    page = keyed.get("/cases")
    assert page.status_code == 200 and "data-logout" in page.text and "(read)" in page.text
    # Another key's job is as absent on the pages as in the API; its case is shared, its policy not.
    assert keyed.get(f"/jobs/{mine.id}").status_code == 404
    case = keyed.get(f"/cases/{mine.result['case']['id']}").text
    assert "belongs to another key" in case
    jobs_page = keyed.get("/jobs").text
    assert "data-cancel-job" not in jobs_page  # a reader cannot cancel
    assert 'id="cycle-form"' not in keyed.get("/self-learning").text  # nor start a cycle
    # A bearer key works for pages as for the API.
    keyed.cookies.clear()
    assert (
        keyed.get("/algorithms", headers={"Authorization": f"Bearer {reader}"}).status_code == 200
    )
    # A revoked key's cookie sends the browser to log in again.
    assert keyed.post("/v1/session", json={"key": reader}).status_code == 200
    keys.revoke_key(lib, reader.split("_")[1])
    assert keyed.get("/cases", follow_redirects=False).status_code == 303


def test_the_worker_reads_cbam_attention_over_an_agents_view() -> None:
    """worker.attention_maps on an untrained CRL-CBAM network: four steps of a test episode, each a
    G x G map in [0, 1] beside the agent's grid; none without CBAM."""
    from learn.common import policy_blob
    from learn.crl_cbam.params import CrlCbamParams
    from learn.crl_cbam.trainer import QNetwork
    from sim import preset
    from sim.observation import CHANNELS, GRID
    from worker.attention_maps import FORMAT, attention_maps

    spec = preset("formation-5")
    hp = CrlCbamParams(channels=8, hidden=32, heads=2, head_dim=8)
    doc = json.loads(
        attention_maps(
            policy_blob("crl_cbam", hp.model_dump(), spec, QNetwork(hp).state_dict()), spec
        )
    )
    assert doc["format"] == FORMAT and doc["grid"] == GRID and doc["channels"] == list(CHANNELS)
    assert (
        len(doc["steps"]) == 4
        and doc["steps"][0]["t"] == 0
        and doc["steps"][-1]["t"] == doc["episode_steps"] - 1
    )
    for step in doc["steps"]:
        values = [v for row in step["attention"] for v in row]
        assert len(values) == GRID * GRID and all(0.0 <= v <= 1.0 for v in values)
        assert set(step["view"]) == set(CHANNELS) and len(step["view"]["walls"]) == GRID
    off = hp.model_copy(update={"use_cbam": False})
    assert (
        attention_maps(
            policy_blob("crl_cbam", off.model_dump(), spec, QNetwork(off).state_dict()), spec
        )
        is None
    )
