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
from markupsafe import escape
from sqlalchemy import delete

from app.artifacts import service as artifact_store
from app.auth import keys
from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.library.service import bump
from app.models import Case, CaseEvent, CaseResult, Cycle, Job
from app.web import job_view
from tests.conftest import keyed_app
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
        JobIn(
            preset=preset, hyperparameters=hp, budget={"env_steps": 1000}, restarts=restarts
        ).submission(),
        owner=owner,
    )
    for i, run in enumerate(list(job.runs)):
        assert job_runs.claim_run(db, run.id, "w") is not None
        artifact_store.save_artifact(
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
        job_runs.finish_run(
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
    monkeypatch.setattr("app.queue.dispatch", lambda run_id, to=None: False)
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
    queued = jobs.create_job(
        lib, JobIn(preset="formation-5", budget={"env_steps": 5000}).submission()
    )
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
    again = jobs.create_job(
        lib, JobIn(preset="formation-5", budget={"env_steps": 1000}).submission()
    )
    page = web.get(f"/jobs/{again.id}").text
    assert 'id="selection-neighbours"' in page and f"/cases/{done.result['case']['id']}" in page
    assert 'data-live="1"' in web.get(f"/jobs/{again.id}/live").text
    assert web.get(f"/jobs/{'f' * 32}").status_code == 404


def job_with_a_target(db: Any) -> Job:
    """An `auto` job without a budget, so the library proposes one and the default target:
    restart 0 has trained 8,000 env steps in 40 s and reached 78 % on its curve, restart 1 waits."""
    job = jobs.create_job(db, JobIn(preset="formation-5", restarts=2).submission())
    first = min(job.runs, key=lambda r: r.restart)
    assert job_runs.claim_run(db, first.id, "w") is not None
    point = {"env_steps": 8000, "success_rate": 78.0, "mean_reward": -0.3}
    first.env_steps, first.curve = 8000, [{**point, "success_rate": 40.0}, point]
    first.progress = {"env_steps": 8000, "wall_s": 40.0, "evaluation": point}
    db.flush()
    db.refresh(job)
    return job


def finish_with_stops(db: Any, job: Job, stops: list[dict[str, Any]]) -> Job:
    """Every restart finished as the worker leaves it: the stop rule's outcome in its progress."""
    for run, stop in zip(sorted(job.runs, key=lambda r: r.restart), stops, strict=True):
        if run.status == "queued":
            assert job_runs.claim_run(db, run.id, "w") is not None
        run.progress = {**(run.progress or {}), "stop": {**stop, "checks": [{"met": True}]}}
        job_runs.finish_run(
            db,
            run,
            "succeeded",
            metrics={**METRICS, "success_rate": 96.0},
            curve=curve(1),
            policy_blob=b"weights",
            wall_s=3.0,
            env_steps=stop["env_steps"],
            worker="w",
        )
    db.flush()
    db.refresh(job)
    assert job.status == "succeeded", job.error
    return job


def test_the_job_page_shows_the_target_the_time_left_the_budget_and_each_stop(
    web: TestClient, lib: Any
) -> None:
    job = job_with_a_target(lib)
    budget = job.selection["budget"]
    assert job.target and job.selection["target"]["source"] == "default"
    schedule, cap = job.schedule_env_steps, job.budget_env_steps
    assert budget["source"] == "size" and schedule is not None and cap > schedule
    page = web.get(f"/jobs/{job.id}").text
    assert 'id="target-progress"' in page and "78 % of a 95 % target" in page
    # 200 env steps a second: restart 0 has schedule - 8,000 steps left, restart 1 all of them.
    eta = job_view.duration((schedule - 8000) / 200 + schedule / 200)
    assert f"About {eta} of training left" in page and re.search(r"\d+ min \d+ s", eta)
    plan = page[page.index('id="plan"') :]
    assert "Target: <strong>95 %</strong>" in plan and "the default of &#39;auto&#39; jobs" in plan
    assert (
        f"schedules over <strong>{schedule:,}</strong>" in plan and f"cap <strong>{cap:,}" in plan
    )
    assert "from the scenario&#39;s size" in plan and str(escape(budget["why"])) in plan
    why = plan[plan.index('id="why"') :]
    for label in ("algorithm", "hyperparameters", "warm start", "target", "budget"):
        assert f"<dt>{label}</dt>" in why, label
    assert str(escape(job.selection["why"]["target"])) in why
    restart_1 = web.get(f"/jobs/{job.id}/live").text.split("<tr><td>1</td>")[1]
    assert f"{job_view.duration(schedule / 200)} left" in restart_1.split("</tr>")[0]
    listing = web.get("/jobs").text
    assert f'<small class="muted target">target 95 % · {eta} left</small>' in listing

    done = finish_with_stops(
        lib,
        job,
        [
            {"reason": "target_met", "env_steps": 24000, "target": 95.0},
            {"reason": "plateau", "env_steps": 30000},
        ],
    )
    assert [r["stop"]["reason"] for r in done.result["restarts"]] == ["target_met", "plateau"]
    page = web.get(f"/jobs/{done.id}").text
    for label in ("target met at 24,000 env steps", "plateau at 30,000 env steps"):
        assert f'title="{label}"' in page, label
    assert 'id="eta"' not in page and 'id="recall"' not in page  # over, and it trained
    assert '<small class="muted target">target 95 %</small>' in web.get("/jobs").text  # no ETA


def test_a_recalled_job_says_the_library_answered_it(web: TestClient, lib: Any) -> None:
    job = jobs.create_job(
        lib, JobIn(preset="formation-5", target={"success_rate": 80}).submission()
    )
    assert job.selection["target"]["source"] == "user"
    done = finish_with_stops(lib, job, [{"reason": "recalled", "env_steps": 0, "target": 80.0}])
    assert done.result["recall"]["why"]
    page = web.get(f"/jobs/{done.id}").text
    assert 'id="recall"' in page and str(escape(done.result["recall"]["why"])) in page
    assert 'title="recalled, not trained at 0 env steps"' in page and "set by the user" in page


def test_a_job_from_before_the_stop_rule_still_renders(web: TestClient, lib: Any) -> None:
    """No target, budget or why in its selection, no schedule, no stop on its runs."""
    old = finished_job(lib, "formation-5", restarts=1)
    old.selection = {k: v for k, v in old.selection.items() if k not in ("target", "budget", "why")}
    old.target, old.schedule_env_steps = None, None
    for run in old.runs:
        run.progress = None
    old.result = {
        **old.result,
        "restarts": [{k: v for k, v in r.items() if k != "stop"} for r in old.result["restarts"]],
    }
    lib.flush()
    resp = web.get(f"/jobs/{old.id}")
    assert resp.status_code == 200, resp.text[-2000:]
    page = resp.text
    assert "No target: every restart trains to its cap." in page
    assert "schedules over <strong>1,000</strong>" in page and "from the user&#39;s budget" in page
    assert 'id="why"' not in page and 'id="target-progress"' not in page
    assert 'id="restarts"' in page and "/checkpoint" in page
    assert web.get("/jobs").status_code == 200 and "target" not in web.get("/jobs/live").text


def test_job_view_formats_durations_and_stops() -> None:
    assert [job_view.duration(s) for s in (None, 0, 44.6, 200, 3600 + 5 * 60 + 9)] == [
        "—",
        "0 s",
        "45 s",
        "3 min 20 s",
        "1 h 05 min",
    ]
    assert job_view.percent(99.5) == "99.5 %" and job_view.percent(95.0) == "95 %"
    assert job_view.stop_label({"reason": "budget_spent", "env_steps": 48000}) == (
        "budget spent at 48,000 env steps"
    )
    assert job_view.stop_label(None) == "" and job_view.stop_label({"reason": "new"}) == "new"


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
        "target.success_rate",
        "restarts",
        "eval_episodes",
        "hyperparameters.lr",
    ):
        assert f'data-error-for="{name}"' in form, name
    # The budget is optional (blank: the library proposes one) and so is the target.
    budget = re.search(r'<input id="budget\.env_steps"[^>]*>', form)
    assert budget and "value=" not in budget.group(0) and "proposed by the library" in form
    target = re.search(r'<input id="target\.success_rate"[^>]*>', form)
    assert target and 'data-path="target.success_rate"' in target.group(0)
    assert "value=" not in target.group(0) and '"none": train to the cap' in form
    algos = web.get("/algorithms").text
    for (
        entry
    ) in registry.ALGORITHMS.values():  # read from the registry: every algorithm appears by itself
        assert f'id="algorithm-{entry.name}"' in algos
        for p in entry.space():
            assert f">{p['name']}<" in algos
        # The card says so of exactly the algorithms whose networks are sized for one team.
        card = algos.split(f'id="algorithm-{entry.name}"', 1)[1].split("</h2>", 1)[0]
        assert ("tied to the team size" in card) != entry.capabilities.team_size_free, entry.name
    finished_job(lib, "formation-5")
    from app.self_learning import service as self_learning

    cycle, _ = self_learning.start_cycle(
        lib, plan=self_learning.make_plan(None), trigger="api", actor="local"
    )
    sl = web.get("/self-learning").text
    assert f'id="cycle-{cycle.id}"' in sl and "Sampled" in sl and "Tried" in sl and "Kept" in sl
    assert 'id="cycle-form"' in sl  # the open local principal is an admin


@pytest.fixture
def keyed(monkeypatch: pytest.MonkeyPatch, lib: Any) -> Iterator[TestClient]:
    """keyed_app on an empty library."""
    with keyed_app(monkeypatch, lib) as c:
        yield c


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
    for elsewhere in (
        "https://evil.example",
        "//evil.example",
        "/\\evil.example",
        "/\t/evil.example",  # browsers drop the tab: //evil.example
        "/\n/evil.example",
        "/ /evil.example",
    ):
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
