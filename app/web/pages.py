"""The dashboard's pages, served at / by the API's own app.

Pages read the database through the same service functions and views as the API and render
Jinja2 templates with plots drawn as inline SVG on the server (app/web/charts.py). Writes never
happen here: the pages' few lines of JavaScript (static/app.js) call the API itself with the
session cookie and the CSRF header, so every rule of the API (scopes, ownership, validation)
holds in the browser too. Live parts of a page are HTML fragments the page polls (`.../live`).

Pages authenticate like the API (a Bearer key, the session cookie, or the open local principal);
when that fails with 401 the browser is sent to /login, other refusals render as an HTML page.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal
from urllib.parse import quote, urlencode

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.security import HTTPAuthorizationCredentials
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from app import pagination as queries
from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactKind
from app.auth.service import Principal, bearer, current_principal
from app.db import by_id
from app.deps import SessionDep
from app.errors import CogrlError, Invalid
from app.http_errors import as_validation_error, http_status
from app.jobs import queries as job_queries
from app.jobs import service as job_service
from app.jobs.schemas import JobOut
from app.library import importance, matcher
from app.library import queries as library_queries
from app.library.budgets import DEFAULT_TARGET
from app.library.service import state_token
from app.models import (
    JOB_STATUSES,
    TERMINAL,
    Case,
    CaseResult,
    CycleStatus,
    Job,
    JobStatusName,
    PolicyRecord,
)
from app.policies import service as policy_access
from app.scenarios.schemas import PresetName
from app.self_learning import queries as cycle_queries
from app.self_learning.service import cycle_view
from app.settings import get_settings
from app.web import charts, job_view
from learn import registry
from sim.spec import LIMITS, PRESETS, ScenarioSpec

HERE = Path(__file__).parent
templates = Jinja2Templates(directory=HERE / "templates")
templates.env.globals.update(bar=charts.progress_bar, terminal=TERMINAL)
templates.env.filters.update(
    duration=job_view.duration,
    pct=job_view.percent,
    stop=job_view.stop_label,
    stop_reason=job_view.stop_reason,
)
router = APIRouter(include_in_schema=False)
static = StaticFiles(directory=HERE / "static")


# --- who is looking --------------------------------------------------------------------------


class LoginRequired(Exception):
    """A page asked without valid credentials: the browser goes to /login and comes back."""

    def __init__(self, next_url: str) -> None:
        self.next_url = next_url


class PageError(Exception):
    def __init__(self, status_code: int, message: str) -> None:
        self.status_code, self.message = status_code, message


async def page_principal(
    request: Request,
    session: SessionDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
) -> Principal:
    try:
        principal = await current_principal(request, session, credentials)
    except HTTPException as exc:
        if exc.status_code == 401:
            url = request.url.path + (f"?{request.url.query}" if request.url.query else "")
            raise LoginRequired(url) from exc
        raise PageError(exc.status_code, str(exc.detail)) from exc
    if not principal.can("read"):
        raise PageError(403, "this key lacks the 'read' scope")
    return principal


Viewer = Annotated[Principal, Depends(page_principal)]


def login_redirect(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, LoginRequired)
    return RedirectResponse(f"/login?next={quote(exc.next_url, safe='')}", status_code=303)


def page_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, PageError)
    return templates.TemplateResponse(
        request,
        "error.html",
        {"status": exc.status_code, "message": exc.message, "principal": None},
        status_code=exc.status_code,
    )


def is_page(request: Request) -> bool:
    return not request.url.path.startswith(
        ("/v1/", "/healthz", "/readyz", "/openapi.json", "/docs")
    )


def page_validation_error(request: Request, exc: RequestValidationError) -> Response:
    """A bad query parameter of a page: 422 as an HTML page whose message names the parameter."""
    msgs = [
        f"{'.'.join(str(p) for p in e.get('loc', ()) if p != 'query')}: {e.get('msg', '')}"
        for e in exc.errors()
    ]
    return templates.TemplateResponse(
        request,
        "error.html",
        {"status": 422, "message": "; ".join(msgs), "principal": None},
        status_code=422,
    )


def page_domain_error(request: Request, exc: CogrlError) -> Response:
    """A service's refusal on a page: a 422 as page_validation_error does it, others by their status."""
    if isinstance(exc, Invalid):
        return page_validation_error(request, as_validation_error(exc))
    return page_error(request, PageError(http_status(exc), exc.message))


def render(
    request: Request, name: str, principal: Principal | None, **context: Any
) -> HTMLResponse:
    context.update(principal=principal, auth=get_settings().auth, path=request.url.path)
    return templates.TemplateResponse(request, name, context)


def fragment(request: Request, name: str, **context: Any) -> HTMLResponse:
    return templates.TemplateResponse(request, name, context, headers={"Cache-Control": "no-store"})


def page_url(request: Request, **changes: Any) -> str:
    """This page's URL with some query parameters changed (None drops one)."""
    params = dict(request.query_params)
    for k, v in changes.items():
        if v is None:
            params.pop(k, None)
        else:
            params[k] = str(v)
    return request.url.path + ("?" + urlencode(params) if params else "")


# --- shared views ----------------------------------------------------------------------------


def scenario_label(body: dict[str, Any]) -> str:
    return f"{body.get('kind', '?')} n={body.get('n_agents')} m={body.get('n_landmarks')} L={body.get('map_size')} m"


def metric(metrics: dict[str, Any] | None, key: str) -> float | None:
    """A case's aggregated metric (a {mean, std, ...} dict) or a run's plain number."""
    v = (metrics or {}).get(key)
    return v.get("mean") if isinstance(v, dict) else v


def key_hyperparameters(
    algorithm: str, hp: dict[str, Any], limit: int = 4
) -> list[tuple[str, Any]]:
    """The hyperparameters that differ from the registry's defaults: what makes this choice this one."""
    try:
        defaults = registry.get(algorithm).defaults()
    except KeyError:
        return list(hp.items())[:limit]
    return [(k, v) for k, v in hp.items() if defaults.get(k) != v][:limit]


templates.env.globals.update(scenario=scenario_label, metric=metric, key_hp=key_hyperparameters)


def _fmt_time(value: datetime | None) -> str:
    if value is None:
        return "—"
    return value.astimezone(UTC).strftime("%Y-%m-%d %H:%M")


def _num(value: Any, digits: int = 3) -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) < 1000 else f"{value:,.0f}"
    return str(value)


templates.env.filters.update(when=_fmt_time, num=_num)


def curves_of(session: SessionDep, job_id: str) -> list[list[dict[str, Any]]]:
    return [curve for _, curve in job_queries.restart_curves(session, job_id)]


def curve_charts(curves: list[list[dict[str, Any]]]) -> list[Any]:
    out = [
        charts.band_chart(
            curves,
            "success_rate",
            "success rate %",
            "validation success rate over training",
            (0, 100),
        ),
        charts.band_chart(
            curves, "mean_reward", "reward per step", "validation reward over training"
        ),
    ]
    return [c for c in out if c is not None]


def policy_assets(
    session: SessionDep, policy_id: str | None, principal: Principal
) -> dict[str, Any] | None:
    """What the page can show of a policy: its downloads, picture and attention (if this caller may see them)."""
    if not policy_id:
        return None
    policy = session.get(PolicyRecord, policy_id)
    if policy is None:
        return None
    if policy_access.find_policy_for(session, principal, policy.id) is None:  # shown, not opened
        return {"id": policy.id, "hidden": True}
    kinds = artifact_store.artifact_kinds(session, policy.run_id)
    attention = None
    if ArtifactKind.ATTENTION in kinds:
        art = artifact_store.newest_run_artifact(session, policy.run_id, ArtifactKind.ATTENTION)
        doc = json.loads(artifact_store.artifact_bytes(art)) if art is not None else None
        if doc:
            attention = {
                "agent": doc["agent"],
                "seed": doc["seed"],
                "episode_steps": doc["episode_steps"],
                "maps": [
                    (
                        s["t"],
                        charts.attention_map(
                            s["attention"],
                            s["view"],
                            f"attention of agent {doc['agent']} at step {s['t']}",
                        ),
                    )
                    for s in doc["steps"]
                ],
            }
    hp = policy.hyperparameters or {}
    return {
        "id": policy.id,
        "hidden": False,
        "published": policy.published_at is not None,
        "algorithm": policy.algorithm,
        "picture": "picture" in kinds,
        "episode": ArtifactKind.EPISODE in kinds,
        "attention": attention,
        "why_no_attention": (
            None
            if attention
            else "CBAM is off for this policy (use_cbam: false)"
            if hp.get("use_cbam") is False
            else f"{policy.algorithm} has no CBAM spatial attention"
            if "use_cbam" not in hp
            else "this policy was trained before attention maps were recorded"
        ),
    }


# --- pages -----------------------------------------------------------------------------------


@router.get("/", response_class=HTMLResponse)
def home(_: Viewer) -> Response:
    return RedirectResponse("/cases", status_code=303)


@router.get("/login", response_class=HTMLResponse)
def login(
    request: Request, next: Annotated[str, Query(max_length=2000)] = "/cases"
) -> HTMLResponse:
    return render(request, "login.html", None, next=same_site(next))


def same_site(path: str) -> str:
    """Where a login may send the browser: a path of this site, else /cases. "//host" and
    "/\\host" are other sites, and browsers drop tabs and newlines from a URL, so "/", a tab, then
    "/host" is one too: no control character, space or backslash is let through."""
    bad = any(c == "\\" or c.isspace() or ord(c) < 0x20 or ord(c) == 0x7F for c in path)
    return path if path.startswith("/") and not path.startswith("//") and not bad else "/cases"


CaseSort = Literal[
    "improved", "updated", "created", "n_agents", "success", "steps", "reward", "score", "restarts"
]


# The library's count and chart change only when the library does, and every write to a case
# changes library_state's token (app.library.service.bump): they are kept per token and filter,
# so a page view costs one primary-key read for them instead of a pass over every case.
_summaries: dict[
    tuple[Any, ...], tuple[int, dict[str, list[tuple[int, float, int]]], list[str]]
] = {}
_SUMMARIES_KEPT = 256


def _library_summary(
    session: SessionDep, filters: tuple[Any, ...], where: list[Any]
) -> tuple[int, dict[str, list[tuple[int, float, int]]], list[str]]:
    key = (str(session.get_bind().engine.url), state_token(session), filters)
    if key in _summaries:
        return _summaries[key]
    # One pass: the chart's groups also count the cases (their sum is the total).
    grouped = library_queries.outcome_groups(session, where)
    series: dict[str, list[tuple[int, float, int]]] = {}
    total = sum(int(row[3]) for row in grouped)
    for alg, n, mean, count in grouped:
        if n is not None and mean is not None:
            series.setdefault(alg, []).append((int(n), float(mean), int(count)))
    algorithms = sorted(set(registry.ALGORITHMS) | library_queries.case_algorithms(session))
    if len(_summaries) >= _SUMMARIES_KEPT:
        _summaries.clear()
    _summaries[key] = (total, series, algorithms)
    return _summaries[key]


@router.get("/cases", response_class=HTMLResponse)
def cases_page(
    request: Request,
    session: SessionDep,
    principal: Viewer,
    kind: Annotated[Literal["formation", "containment"] | None, Query()] = None,
    algorithm: Annotated[str | None, Query(max_length=32)] = None,
    origin: Annotated[
        Literal["online", "self_learning", "seeded", "imported"] | None, Query()
    ] = None,
    status: Annotated[Literal["active", "quarantined"] | None, Query()] = None,
    n_min: Annotated[int | None, Query(ge=1, le=200)] = None,
    n_max: Annotated[int | None, Query(ge=1, le=200)] = None,
    sort: Annotated[CaseSort, Query()] = "improved",
    order: Annotated[Literal["asc", "desc"], Query()] = "desc",
    page: Annotated[int, Query(ge=1, le=100_000)] = 1,
    per_page: Annotated[int, Query(ge=1, le=200)] = 50,
) -> HTMLResponse:
    """The case library: one row per case, filtered, sorted and paginated in SQL; the chart
    aggregates outcome by team size and algorithm in SQL too, so neither grows with the library."""
    if (
        algorithm
        and algorithm not in registry.ALGORITHMS
        and not library_queries.algorithm_in_library(session, algorithm)
    ):
        raise RequestValidationError(
            [
                {
                    "loc": ("query", "algorithm"),
                    "msg": f"unknown algorithm {algorithm!r}",
                    "type": "value_error",
                }
            ]
        )
    where = library_queries.case_filters(kind, algorithm, origin, status, n_min, n_max)
    total, series, algorithms = _library_summary(
        session, (kind, algorithm, origin, status, n_min, n_max), where
    )
    rows = library_queries.case_rows(
        session, where, sort, order, per_page, queries.page_offset(page, per_page)
    )
    pages = queries.page_count(total, per_page)
    return render(
        request,
        "cases.html",
        principal,
        rows=rows,
        total=total,
        page=page,
        pages=pages,
        per_page=per_page,
        chart=charts.outcome_chart(series, "success rate against team size, by algorithm"),
        algorithms=algorithms,
        filters={
            "kind": kind,
            "algorithm": algorithm,
            "origin": origin,
            "status": status,
            "n_min": n_min,
            "n_max": n_max,
            "sort": sort,
            "order": order,
        },
        url=lambda **kw: page_url(request, **kw),
    )


# A case's history on its page: the newest results first, this many a page.
HISTORY_PER_PAGE = 50


@router.get("/cases/{case_id}", response_class=HTMLResponse)
def case_page(
    case_id: str,
    request: Request,
    session: SessionDep,
    principal: Viewer,
    results_page: Annotated[int, Query(ge=1, le=100_000)] = 1,
) -> HTMLResponse:
    case = by_id(session, Case, case_id)
    if case is None:
        raise PageError(404, f"case {case_id[:64]} not found")
    results = library_queries.case_history(
        session,
        case.id,
        HISTORY_PER_PAGE,
        queries.page_offset(results_page, HISTORY_PER_PAGE, "results_page"),
        newest_first=True,
    )
    best = session.get(CaseResult, case.best_result_id) if case.best_result_id else None
    # Neighbours as cognitive control sees them: the active library, scaled kND distance. The
    # matcher follows a change by its changed rows (app.library.matcher), so this is current.
    snap = matcher.snapshot(session)
    found = matcher.nearest(snap, case.features, 6, exclude=[case.id])[:5]
    near = library_queries.cases_by_id(session, [m.case_id for m in found])
    specs = library_queries.spec_bodies(session, list(near))
    neighbours = [
        {"match": m, "case": near[m.case_id], "body": specs.get(m.case_id, {})}
        for m in found
        if m.case_id in near
    ]
    best_job = session.get(Job, best.job_id) if best is not None and best.job_id else None
    visible = (
        job_service.find_job_for(session, principal, best_job.id) if best_job is not None else None
    )
    curves = curves_of(session, visible.id) if visible is not None else []
    policy_id = (best_job.result or {}).get("policy_id") if best_job is not None else None
    return render(
        request,
        "case.html",
        principal,
        case=case,
        results=results.items,
        results_total=results.total,
        results_exact=results.total_exact,
        results_page=results_page,
        results_pages=queries.page_count(results.total, HISTORY_PER_PAGE),
        url=lambda **kw: page_url(request, **kw),
        best=best,
        best_job=best_job,
        neighbours=neighbours,
        curves=curve_charts(curves),
        policy=policy_assets(session, policy_id, principal),
        library_size=len(snap),
        lineage=library_queries.lineage(session, best_job),
    )


def _jobs_context(
    session: SessionDep, principal: Principal, status: str | None, page: int, per_page: int
) -> dict[str, Any]:
    listing = job_queries.list_jobs(
        session, per_page, queries.page_offset(page, per_page), owner=principal.owner, status=status
    )
    return {
        "jobs": [JobOut.of(j).model_dump() for j in listing.items],
        "total": listing.total,
        "total_exact": listing.total_exact,
        "page": page,
        "pages": queries.page_count(listing.total, per_page),
        "status": status,
        "per_page": per_page,
    }


@router.get("/jobs", response_class=HTMLResponse)
def jobs_page(
    request: Request,
    session: SessionDep,
    principal: Viewer,
    status: Annotated[JobStatusName | None, Query()] = None,
    page: Annotated[int, Query(ge=1, le=100_000)] = 1,
    per_page: Annotated[int, Query(ge=1, le=200)] = 25,
) -> HTMLResponse:
    return render(
        request,
        "jobs.html",
        principal,
        statuses=JOB_STATUSES,
        url=lambda **kw: page_url(request, **kw),
        live_url=page_url(request).replace("/jobs", "/jobs/live", 1),
        **_jobs_context(session, principal, status, page, per_page),
    )


@router.get("/jobs/live", response_class=HTMLResponse)
def jobs_live(
    request: Request,
    session: SessionDep,
    principal: Viewer,
    status: Annotated[JobStatusName | None, Query()] = None,
    page: Annotated[int, Query(ge=1, le=100_000)] = 1,
    per_page: Annotated[int, Query(ge=1, le=200)] = 25,
) -> HTMLResponse:
    """The jobs table alone, for the list page to poll."""
    return fragment(
        request,
        "_jobs_table.html",
        principal=principal,
        **_jobs_context(session, principal, status, page, per_page),
    )


@router.get("/jobs/new", response_class=HTMLResponse)
def new_job_page(
    request: Request,
    principal: Viewer,
    preset: Annotated[PresetName | None, Query()] = "formation-5",
) -> HTMLResponse:
    defaults = ScenarioSpec().to_dict()
    task_fields = [
        "kind",
        "n_agents",
        "n_landmarks",
        "max_steps",
        "success_threshold",
        "collision_penalty",
        "distance_clip",
        "min_ring_radius",
    ]
    env_fields = [
        "map_size",
        "n_obstacles",
        "seed",
        "agent_radius",
        "obstacle_radius",
        "detection_radius",
        "communication_radius",
        "mass",
        "speed",
        "dt",
    ]
    integers = {"n_agents", "n_landmarks", "max_steps", "n_obstacles", "seed"}

    def field(group: str, name: str) -> dict[str, Any]:
        low, high = LIMITS.get(name, (None, None))
        return {
            "group": group,
            "name": name,
            "id": f"{group}.{name}",
            "int": name in integers,
            "low": low,
            "high": high,
            "default": defaults.get(name),
        }

    settings = get_settings()
    return render(
        request,
        "new_job.html",
        principal,
        presets=PRESETS,
        preset=preset,
        task_fields=[field("task", n) for n in task_fields if n != "kind"],
        env_fields=[field("environment", n) for n in env_fields],
        algorithms=list(registry.ALGORITHMS.values()),
        max_env_steps=settings.max_env_steps,
        max_restarts=settings.max_restarts,
        default_target=DEFAULT_TARGET,
        eval_episodes=settings.eval_episodes,
    )


def _job_live_context(session: SessionDep, job: Job, principal: Principal) -> dict[str, Any]:
    view = JobOut.of(job).model_dump()
    result = job.result or {}
    return {
        "job": view,
        "plan": job_view.summary(view),
        "curves": curve_charts(curves_of(session, job.id)),
        "policy": policy_assets(session, result.get("policy_id"), principal),
        "policies": {r["restart"]: r.get("policy_id") for r in result.get("restarts", [])},
    }


@router.get("/jobs/{job_id}", response_class=HTMLResponse)
def job_page(job_id: str, request: Request, session: SessionDep, principal: Viewer) -> HTMLResponse:
    job = job_service.get_job_for(session, principal, job_id)  # NotFound renders as the 404 page
    neighbours = (job.selection or {}).get("neighbours", [])
    return render(
        request,
        "job.html",
        principal,
        neighbours=neighbours,
        **_job_live_context(session, job, principal),
    )


@router.get("/jobs/{job_id}/live", response_class=HTMLResponse)
def job_live(job_id: str, request: Request, session: SessionDep, principal: Viewer) -> HTMLResponse:
    """The job page's live part (progress, curves, results), for the page to poll while it runs."""
    job = job_service.get_job_for(session, principal, job_id)
    return fragment(
        request, "_job_live.html", principal=principal, **_job_live_context(session, job, principal)
    )


@router.get("/algorithms", response_class=HTMLResponse)
def algorithms_page(request: Request, session: SessionDep, principal: Viewer) -> HTMLResponse:
    """Read from the registry itself: an algorithm registered anywhere appears here, with what
    the library's history says of its hyperparameters."""
    return render(
        request,
        "algorithms.html",
        principal,
        algorithms=list(registry.ALGORITHMS.values()),
        importance={a: importance.importances(session, a) for a in registry.ALGORITHMS},
    )


@router.get("/self-learning", response_class=HTMLResponse)
def self_learning_page(
    request: Request,
    session: SessionDep,
    principal: Viewer,
    page: Annotated[int, Query(ge=1, le=100_000)] = 1,
    per_page: Annotated[int, Query(ge=1, le=100)] = 10,
) -> HTMLResponse:
    settings = get_settings()
    listing = cycle_queries.list_cycles(session, per_page, queries.page_offset(page, per_page))
    rows, total = listing.items, listing.total
    interval = settings.self_learning_interval_s or 0
    next_tick = None
    if interval > 0:
        now = datetime.now(UTC).timestamp()
        next_tick = datetime.fromtimestamp((now // interval + 1) * interval, UTC)
    running = any(c.status == CycleStatus.RUNNING for c in rows) or cycle_queries.any_cycle_running(
        session
    )
    return render(
        request,
        "self_learning.html",
        principal,
        cycles=[cycle_view(session, c).model_dump() for c in rows],
        total=total,
        total_exact=listing.total_exact,
        page=page,
        pages=queries.page_count(total, per_page),
        interval=interval,
        next_tick=next_tick,
        running=running,
        settings=settings,
        url=lambda **kw: page_url(request, **kw),
        active_cases=library_queries.count_active_cases(session),
    )
