"""Retake the README's dashboard screenshots from a real library (not a benchmark).

`python -m bench.screenshots` serves the dashboard on the database that `make bench-self-learning`
built (its seeded cases, the cycles and the jobs they ran: real training, real successes) and
photographs each main page with Debian's chromium through Playwright, into docs/screenshots/.
`--database URL --data-dir DIR` points it at another library, e.g. the one `make run` uses.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import httpx

from bench import report, services

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"


def pick(url: str) -> dict[str, str]:
    """The pages worth showing: a case whose choice a cycle changed (its lineage, if it was a
    transfer), the best successful job, the newest cycle."""
    cases = httpx.get(f"{url}/v1/cases", params={"limit": 200}, timeout=30).json()["items"]
    cycles = httpx.get(f"{url}/v1/self-learning/runs", params={"limit": 5}, timeout=30).json()
    jobs = httpx.get(
        f"{url}/v1/jobs", params={"status": "succeeded", "limit": 200}, timeout=30
    ).json()["items"]
    changed = [
        k["case_id"] for c in cycles.get("items", []) for k in c.get("kept", []) if k.get("changed")
    ]
    # The strongest case whose choice a cycle changed (else the strongest): its lineage shows.
    pool = [c for c in cases if c["id"] in changed] or cases
    case = max(pool, key=lambda c: c["score"])["id"]

    def success(j: dict[str, Any]) -> float:
        agg = ((j.get("result") or {}).get("aggregate") or {}).get("success_rate") or {}
        return float(agg.get("mean") or 0)

    # A fine-tuned job that succeeded shows the most: its start, its curves, its policy.
    job = max(jobs, key=lambda j: (bool(j["selection"].get("warm_start")), success(j)))["id"]
    out = {
        "cases": "/cases",
        "case": f"/cases/{case}",
        "jobs": "/jobs",
        "job": f"/jobs/{job}",
        "algorithms": "/algorithms",
        "self-learning": "/self-learning",
    }
    return out


def main(argv: list[str] | None = None) -> None:
    from bench.self_learning import ENV

    ap = report.parser(__doc__, no_write=False)
    ap.add_argument("--database", default=ENV["DATABASE_URL"])
    ap.add_argument("--data-dir", default=ENV["COGRL_DATA_DIR"])
    ap.add_argument("--out", default=str(ROOT / "docs" / "screenshots"))
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    env = {
        **os.environ,
        "DATABASE_URL": args.database,
        "COGRL_DATA_DIR": args.data_dir,
        "COGRL_PROFILE": "development",
        "BROKER_URL": ENV["BROKER_URL"],
    }
    proc, url = services.serve("app.main:app", env)
    try:
        pages = pick(url)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM, headless=True, args=["--no-sandbox"]
            )
            page = browser.new_context(
                viewport={"width": 1280, "height": 800}, base_url=url
            ).new_page()
            for name, path in pages.items():
                response = page.goto(path)
                assert response is not None and response.status == 200, (path, response)
                page.wait_for_load_state("networkidle")
                page.screenshot(path=str(out / f"{name}.png"), full_page=name != "cases")
                print(f"{name}: {path}")
            browser.close()
    finally:
        services.stop([proc])


if __name__ == "__main__":
    main()
