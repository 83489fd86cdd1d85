"""The dashboard in a real browser: Debian's chromium driven by Playwright against a live API and
a live worker (PostgreSQL, Redis). A job is submitted through the form (after the API's
validation errors are shown next to their fields), watched to `succeeded` on its page without a
reload, and found in the case library; a running job is cancelled from the jobs list; a
self-learning cycle is started and cancelled from its page; with keys on, a key logs in and out.

Screenshots of the main pages go to $COGRL_SCREENSHOTS (docs/screenshots for the README:
`COGRL_SCREENSHOTS=docs/screenshots .venv/bin/pytest tests/test_web_browser.py`), else to a
temporary folder.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import ROOT, TINY_HP, Stack, free_port, wait_for

CHROMIUM = "/usr/bin/chromium"
pytestmark = [
    pytest.mark.e2e,
    pytest.mark.skipif(
        not Path(CHROMIUM).exists(),
        reason=f"{CHROMIUM} is missing (apt-get install chromium; .ci/run does)",
    ),
]
TIMEOUT_MS = 300_000  # a tiny job on a shared two-core machine, restarts one after another


@pytest.fixture(scope="module")
def shots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = (
        Path(os.environ["COGRL_SCREENSHOTS"])
        if os.environ.get("COGRL_SCREENSHOTS")
        else tmp_path_factory.mktemp("shots")
    )
    out = out if out.is_absolute() else ROOT / out
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield b
        b.close()


def new_page(browser: Any, url: str) -> tuple[Any, Any, list[str]]:
    ctx = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=url)
    ctx.set_default_timeout(20_000)
    page = ctx.new_page()
    problems: list[str] = []
    page.on("pageerror", lambda e: problems.append(f"script error: {e}"))
    # The API's refusals that a page shows (a 422 next to a field, a bad key's 401) are expected;
    # anything else in the console is a fault of the page.
    page.on(
        "console",
        lambda m: (
            problems.append(f"console: {m.text}")
            if m.type == "error" and not re.search(r"status of (422|401)", m.text)
            else None
        ),
    )
    return ctx, page, problems


@pytest.fixture
def page(browser: Any, stack: Stack) -> Iterator[Any]:
    ctx, pg, problems = new_page(browser, stack.url)
    yield pg
    ctx.close()
    assert not problems, problems


def test_every_page_opens(page: Any) -> None:
    for path, heading in (
        ("/", "Case library"),
        ("/cases", "Case library"),
        ("/jobs", "Jobs"),
        ("/jobs/new", "New job"),
        ("/algorithms", "Algorithms"),
        ("/self-learning", "Self-learning"),
        ("/login", "Log in"),
    ):
        resp = page.goto(path)
        assert resp.status == 200, path
        assert page.locator("h1").first.inner_text().startswith(heading), path
    page.goto("/algorithms")
    assert (
        page.locator("#algorithm-crl_cbam table tbody tr").count() >= 20
    )  # every hyperparameter of the space


def fill_tiny_job(page: Any, env_steps: str) -> None:
    page.select_option("#preset", "formation-5")
    page.select_option("#algorithm", "crl_cbam")
    for name, value in TINY_HP.items():
        page.fill(f"#hp-crl_cbam-{name}", str(value))
    page.fill("#budget\\.env_steps", env_steps)
    page.fill("#restarts", "2")
    page.fill("#eval_episodes", "4")


def test_submit_through_the_form_watch_it_succeed_and_find_its_case(
    page: Any, stack: Stack, shots: Path
) -> None:
    page.goto("/jobs/new")
    fill_tiny_job(page, env_steps="5")
    page.click("button[type=submit]")
    # The API's 422, shown next to the field it names; nothing was submitted.
    error = page.locator('[data-error-for="budget.env_steps"]')
    error.wait_for(state="visible")
    page.wait_for_function(
        "document.querySelector('[data-error-for=\"budget.env_steps\"]').textContent.length > 0"
    )
    assert "greater than or equal to 100" in error.inner_text()
    assert page.locator(".field.invalid #budget\\.env_steps").count() == 1
    assert page.url.endswith("/jobs/new")
    # A hyperparameter out of its bounds: the registry's message, next to that hyperparameter.
    page.fill("#budget\\.env_steps", "400")
    page.fill("#hp-crl_cbam-lr", "5")
    page.click("button[type=submit]")
    lr_error = 'fieldset[data-algorithm="crl_cbam"] [data-error-for="hyperparameters.lr"]'
    page.wait_for_function(f"document.querySelector('{lr_error}').textContent.length > 0")
    assert "0.01" in page.locator(lr_error).inner_text()
    # The other algorithms' `lr` fields (hidden fieldsets) stay clear.
    assert page.locator(
        'fieldset[disabled] [data-error-for="hyperparameters.lr"]'
    ).all_inner_texts() == [""] * (
        page.locator('fieldset[data-algorithm] [data-error-for="hyperparameters.lr"]').count() - 1
    )
    assert (
        page.locator('[data-error-for="budget.env_steps"]').inner_text() == ""
    )  # the fixed field is clear
    page.screenshot(path=str(shots / "new-job.png"), full_page=True)
    assert httpx.get(f"{stack.url}/v1/jobs", timeout=10).json()["total"] == 0

    page.fill("#hp-crl_cbam-lr", "")
    page.click("button[type=submit]")
    page.wait_for_url(re.compile(r".*/jobs/[0-9a-f]{32}$"), timeout=20_000)
    job_id = page.url.rstrip("/").split("/")[-1]
    assert len(job_id) == 32
    job = httpx.get(f"{stack.url}/v1/jobs/{job_id}", timeout=10).json()
    assert (
        job["selection"]["source"] == "user"
        and job["hyperparameters"]["channels"] == TINY_HP["channels"]
    )
    assert job["budget"]["env_steps"] == 400 and job["restarts"] == 2
    # Live: the page updates itself (a marker set now survives), and shows progress on the way.
    page.evaluate("window.__notReloaded = true")
    seen = set()

    def status() -> str:
        s = page.locator("#job-status").inner_text()
        seen.add(s)
        return s

    wait_for(
        lambda: status() in ("succeeded", "failed", "cancelled"),
        TIMEOUT_MS / 1000,
        0.5,
        "the job on its page",
    )
    assert status() == "succeeded", (stack.log("worker")[-3000:], seen)
    assert page.evaluate("window.__notReloaded === true")
    assert seen & {"queued", "running"}, seen
    assert page.locator("#restarts tbody tr").count() == 2
    # The worker's attention maps and picture of the best policy, drawn on the page.
    page.locator("#attention svg.attention").first.wait_for()
    assert page.locator("#attention svg.attention").count() == 4
    assert page.evaluate(
        "document.querySelector('img.trajectory').complete && document.querySelector('img.trajectory').naturalWidth > 0"
    )
    assert page.locator("svg.chart").count() == 2
    page.screenshot(path=str(shots / "job.png"), full_page=True)

    # Its case, from the job page; then in the library.
    page.click("text=Filed into case >> a")
    page.wait_for_url(re.compile(r".*/cases/[0-9a-f]{32}$"))
    case_id = page.url.split("/")[-1]
    assert (
        page.locator("#history tbody tr").count() == 1
        and "first" in page.locator("#history").inner_text()
    )
    assert page.locator("#attention svg.attention").count() == 4
    page.goto("/cases")
    assert page.locator(f'#cases a[href="/cases/{case_id}"]').count() == 1
    assert page.locator("svg.chart").count() == 1


def test_cancel_a_running_job_from_the_jobs_list(page: Any, stack: Stack) -> None:
    body = {
        "preset": "formation-5",
        "algorithm": "crl_cbam",
        "hyperparameters": TINY_HP,
        "budget": {"env_steps": 200000},
        "eval_episodes": 4,
    }
    job = httpx.post(f"{stack.url}/v1/jobs", json=body, timeout=30).json()
    page.goto("/jobs")
    row = page.locator(f'tr[data-job="{job["id"]}"]')
    wait_for(lambda: "running" in row.inner_text(), 120, 0.5, "the job to run (the list polls)")
    row.locator("[data-cancel-job]").click()
    wait_for(
        lambda: "cancelled" in page.locator(f'tr[data-job="{job["id"]}"]').inner_text(),
        60,
        0.5,
        "the cancel on the list",
    )
    assert httpx.get(f"{stack.url}/v1/jobs/{job['id']}", timeout=10).json()["status"] == "cancelled"


def test_start_and_cancel_a_self_learning_cycle(page: Any, stack: Stack) -> None:
    page.goto("/self-learning")
    page.fill("#cycle-form input[name=env_steps]", "400")
    page.fill("#cycle-form input[name=candidate_env_steps]", "200")
    page.fill("#cycle-form input[name=restarts]", "1")
    page.fill("#cycle-form input[name=cases]", "1")
    page.fill("#cycle-form input[name=candidates_per_case]", "1")
    page.click("#cycle-form button[type=submit]")
    page.locator("[data-cancel-cycle]").wait_for()
    cycles = httpx.get(f"{stack.url}/v1/self-learning/runs", timeout=10).json()["items"]
    assert len(cycles) == 1 and cycles[0]["status"] == "running" and len(cycles[0]["sampled"]) == 1
    assert page.locator(f"#cycle-{cycles[0]['id']}").count() == 1
    page.click("[data-cancel-cycle]")
    wait_for(
        lambda: (
            httpx.get(f"{stack.url}/v1/self-learning/runs/{cycles[0]['id']}", timeout=10).json()[
                "status"
            ]
            == "cancelled"
        ),
        60,
        0.5,
        "the cycle to be cancelled",
    )
    page.wait_for_load_state()
    assert "cancelled" in page.locator(f"#cycle-{cycles[0]['id']}").inner_text()


def test_with_keys_on_a_key_logs_in_and_out(browser: Any, stack: Stack) -> None:
    """A second API process on the same database with COGRL_AUTH=keys: pages send the browser
    to log in, the key becomes the session cookie (Secure, which chromium keeps on 127.0.0.1),
    writes from the pages carry the CSRF header, and logging out ends it."""
    from sqlalchemy.orm import Session

    from app.auth import keys
    from app.db import engine_for

    with Session(engine_for(stack.env["DATABASE_URL"])) as s:
        issued = keys.create_key(s, scope="admin", name="browser test")
        s.commit()
    port = free_port()
    env = dict(stack.env, COGRL_AUTH="keys", PORT=str(port))
    log = open(stack.logdir / "api-keys.log", "ab")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "app.main:app",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_for(
            lambda: httpx.get(url + "/healthz", timeout=1).status_code == 200,
            60,
            what="the keyed API",
        )
        ctx, page, problems = new_page(browser, url)
        page.goto("/jobs")
        assert "/login?next=%2Fjobs" in page.url
        page.screenshot(path=str(stack.logdir / "login.png"))
        page.fill("#key", "cgrl_not_a_key")
        page.click("#login-form button[type=submit]")
        page.wait_for_function("document.getElementById('login-error').textContent.length > 0")
        page.fill("#key", issued.key)
        page.click("#login-form button[type=submit]")
        page.wait_for_url("**/jobs")
        assert issued.id in page.locator("header .who").inner_text()
        # A write from a page, with the cookie: cancelling a job goes through (CSRF header sent).
        job = httpx.post(
            f"{url}/v1/jobs",
            headers={"Authorization": f"Bearer {issued.key}"},
            timeout=30,
            json={
                "preset": "formation-5",
                "hyperparameters": TINY_HP,
                "budget": {"env_steps": 200000},
            },
        ).json()
        page.goto(f"/jobs/{job['id']}")
        page.click("[data-cancel-job]")

        def state() -> dict:
            return httpx.get(
                f"{url}/v1/jobs/{job['id']}",
                headers={"Authorization": f"Bearer {issued.key}"},
                timeout=10,
            ).json()

        try:
            wait_for(lambda: state()["cancel_requested"], 30, 0.5, "the cancel")
        except AssertionError as exc:
            raise AssertionError(
                (page.url, page.locator("main").inner_text()[:1500], state()["status"], problems)
            ) from exc
        page.click("[data-logout]")
        page.wait_for_url("**/login")
        page.goto("/cases")
        assert "/login?next=%2Fcases" in page.url
        assert not problems, problems
        ctx.close()
    finally:
        proc.terminate()
        proc.wait(30)
        log.close()


def test_screenshots_of_the_main_pages(page: Any, stack: Stack, shots: Path) -> None:
    """With some synthetic cases beside the real ones (bench/web.py's populate), so the library's
    chart and the neighbour lists have something to show."""
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from bench.web import populate

    with Session(engine_for(stack.env["DATABASE_URL"])) as s:
        populate(s, cases=120, jobs=0, seed=1, cycles=0)
    real = [
        c
        for c in httpx.get(f"{stack.url}/v1/cases", params={"limit": 200}, timeout=10).json()[
            "items"
        ]
        if c["origin"] == "online" and c["best_result_id"] and c["restarts"] == 2
    ]
    jobs = httpx.get(f"{stack.url}/v1/jobs", params={"status": "succeeded"}, timeout=10).json()[
        "items"
    ]
    for name, path in (
        ("cases", "/cases"),
        ("case", f"/cases/{real[0]['id']}"),
        ("jobs", "/jobs"),
        ("algorithms", "/algorithms"),
        ("self-learning", "/self-learning"),
    ):
        assert page.goto(path).status == 200
        page.screenshot(path=str(shots / f"{name}.png"), full_page=name not in ("cases",))
    assert page.goto(f"/jobs/{jobs[0]['id']}").status == 200
