"""The `cogrl` commands that talk to the API through the Python client (cogrl.client): submit a
job and watch it, its status, cancel it, list jobs, cases and policies, download and publish
policies.
`--json` prints the API's answer as it came, for scripts (jq); without it, tables for people.
worker.cli registers them (COMMANDS) beside the commands that run the service's processes."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from app.web.job_view import STOP_LABELS, duration, percent
from cogrl.client import TERMINAL, ApiError, Client, Job

console = Console()

ApiOpt = Annotated[str, typer.Option(envvar="COGRL_API", help="base URL of the API")]
KeyOpt = Annotated[str | None, typer.Option(envvar="COGRL_API_KEY", help="API key (Bearer)")]
JsonOpt = Annotated[bool, typer.Option("--json", help="print the API's JSON answer instead")]


def print_json(data: Any) -> None:
    """JSON on stdout, nothing else: what `--json` promises a script."""
    typer.echo(json.dumps(data, indent=2, sort_keys=True))


def _client(api: str, key: str | None) -> Client:
    return Client(api, api_key=key)


@contextmanager
def _api(api: str, key: str | None) -> Iterator[Client]:
    """The Python client (cogrl.client); a refusal is printed with its status and exits 1."""
    try:
        with _client(api, key) as client:
            yield client
    except ApiError as exc:
        console.print(f"[red]{exc.status or 'error'}[/red] {exc.message}", highlight=False)
        raise typer.Exit(1) from None


def _target(value: str | None) -> float | str | None:
    """--target: a success rate in percent, or "none" (train to the cap); the API checks bounds."""
    if value is None:
        return None
    if value.strip().lower() == "none":
        return "none"
    try:
        return float(value.strip().rstrip("%"))
    except ValueError:
        raise typer.BadParameter(
            f"a success rate in percent or 'none', got {value!r}", param_hint="--target"
        ) from None


def submit(
    preset: Annotated[str | None, typer.Option(help="a preset such as formation-5")] = None,
    spec_file: Annotated[Path | None, typer.Option("--file", help="a JSON job body")] = None,
    algorithm: Annotated[str, typer.Option()] = "auto",
    env_steps: Annotated[
        int | None,
        typer.Option(help="the most env steps per restart; unset: the library proposes a budget"),
    ] = None,
    target: Annotated[
        str | None,
        typer.Option(
            help="success rate (percent) at which a restart stops, or 'none' to train to the cap; "
            "unset: 95 for auto, none for a named algorithm"
        ),
    ] = None,
    restarts: Annotated[int, typer.Option()] = 1,
    device: Annotated[
        str | None,
        typer.Option(help="cpu or gpu: the queue its restarts train from (unset: the service's)"),
    ] = None,
    wait: Annotated[bool, typer.Option(help="wait with a progress bar")] = True,
    poll_s: Annotated[float, typer.Option("--poll", help="seconds between progress polls")] = 1.0,
    as_json: JsonOpt = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """Submit a job and (by default) wait for it with a progress bar. With --json the job's JSON
    is printed: at once with --no-wait, else when it ends."""
    if spec_file:
        body = json.loads(spec_file.read_text())
    elif preset:
        body = {"preset": preset, "algorithm": algorithm, "restarts": restarts}
    else:
        console.print("give --preset or --file")
        raise typer.Exit(2)
    goal = _target(target)
    with _api(api, key) as client:
        # Given options override the file's body; unset, the body (or the library) decides.
        job = client.submit(body, env_steps=env_steps, target=goal, device=device)
        if as_json:
            if wait:
                job = client.wait(job["id"], poll_s=poll_s)
            print_json(job)
            if wait and job["status"] != "succeeded":
                raise typer.Exit(1)
            return
        sel = job["selection"]
        console.print(
            f"job {job['id']} queued: {sel['algorithm']} ({sel['source']}: {sel['reason']})"
        )
        console.print(_plan_line(job), markup=False, highlight=False)
        if not wait:
            return
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f}%"),
            TimeElapsedColumn(),
            console=console,
        ) as bar:
            task = bar.add_task(job["status"], total=1.0)

            def show(state: Job) -> None:
                bar.update(
                    task, completed=state["progress"]["fraction"], description=progress_line(state)
                )

            job = client.wait(job["id"], poll_s=poll_s, progress=show)
        _print_result(job)
        if job["status"] != "succeeded":
            raise typer.Exit(1)


def _plan_line(job: Job) -> str:
    """The target and the budget the job's runs got, and where the budget came from."""
    sel, budget = job.get("selection") or {}, job.get("budget") or {}
    goal = sel.get("target") or job.get("target")
    proposal = sel.get("budget") or {}
    aim = (
        f"target {percent(goal['success_rate'])}"
        + (" (the default)" if goal.get("source") == "default" else "")
        if goal
        else "no target: trains to the cap"
    )
    cap = budget.get("env_steps", 0)
    steps = budget.get("schedule_env_steps") or cap
    why = f" ({proposal['source']}: {proposal['why']})" if proposal.get("why") else ""
    return f"{aim}; budget {steps:,} env steps per restart, cap {cap:,}{why}"


def progress_line(state: Job) -> str:
    """The bar's words: status, best success against the target (or the latest success without
    one), and the time left once the service can tell."""
    progress = state.get("progress") or {}
    words = [state["status"]]
    aim, best = progress.get("target_success_rate"), progress.get("best_success_rate")
    latest = progress.get("latest_evaluation") or {}
    if aim:
        words.append(
            f"best {percent(best)} of {percent(aim)} target"
            if best is not None
            else f"target {percent(aim)}"
        )
    elif latest:
        words.append(f"success {latest.get('success_rate', 0):.0f}%")
    eta = progress.get("eta_s")
    if eta is not None and state["status"] not in TERMINAL:
        words.append(f"{duration(eta)} left")
    return "  ".join(words)


def _stop_cell(stop: dict[str, Any] | None) -> str:
    if not stop or not stop.get("reason"):
        return ""
    label = STOP_LABELS.get(stop["reason"], stop["reason"])
    steps = stop.get("env_steps")
    return f"{label} at {steps:,}" if isinstance(steps, int) else label


def _print_result(job: Job) -> None:
    console.print(
        f"job {job['id']}: [bold]{job['status']}[/bold]"
        + (f" ({job['error']})" if job.get("error") else "")
    )
    result = job.get("result")
    if not result:
        return
    t = Table(
        "restart", "success %", "steps", "reward/step", "collisions", "stop (env steps)", "policy"
    )
    for r in result["restarts"]:
        t.add_row(
            str(r["restart"]),
            f"{r['success_rate']:.1f}",
            f"{r['mean_steps']:.1f}",
            f"{r['mean_reward']:.3f}",
            f"{r['collisions']:.1f}",
            _stop_cell(r.get("stop")),
            r.get("policy_id") or "",
        )
    console.print(t)
    recall = result.get("recall")
    if recall:
        console.print(
            f"recalled policy {recall.get('policy_id')} of case {recall.get('case_id')}: "
            f"{recall.get('why')}",
            markup=False,
            highlight=False,
        )
    case = result.get("case") or {}
    console.print(f"case {case.get('id')}: {case.get('outcome')} ({case.get('reason')})")


def list_jobs(
    limit: int = 20,
    status: Annotated[str | None, typer.Option(help="queued, running, succeeded, ...")] = None,
    as_json: JsonOpt = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """List jobs, newest first."""
    with _api(api, key) as client:
        page = client.list_jobs(limit=limit, status=status)
    if as_json:
        print_json(page)
        return
    t = Table("id", "status", "algorithm", "scenario", "progress", "success %")
    for j in page["items"]:
        b = j["spec"]["body"]
        agg = ((j.get("result") or {}).get("aggregate") or {}).get("success_rate", {})
        t.add_row(
            j["id"],
            j["status"],
            j["algorithm"],
            f"{b['kind']} n={b['n_agents']} m={b['n_landmarks']} L={b['map_size']}",
            f"{100 * j['progress']['fraction']:.0f}%",
            f"{agg['mean']:.1f}" if agg else "",
        )
    console.print(t)
    more = "" if page.get("total_exact", True) else "+"  # counted up to 10,000
    console.print(f"{page['total']}{more} job(s)")


def list_cases(
    limit: int = 50,
    as_json: JsonOpt = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """List the case library."""
    with _api(api, key) as client:
        page = client.list_cases(limit=limit)
    if as_json:
        print_json(page)
        return
    t = Table("id", "scenario", "algorithm", "score", "success %", "restarts", "origin", "status")
    for c in page["items"]:
        b = c["spec"]["body"]
        sr = (c["metrics"].get("success_rate") or {}).get("mean")
        t.add_row(
            c["id"],
            f"{b['kind']} n={b['n_agents']} m={b['n_landmarks']} L={b['map_size']}",
            c["algorithm"],
            f"{c['score']:.3f}±{c['score_std']:.3f}",
            f"{sr:.1f}" if sr is not None else "",
            str(c["restarts"]),
            c["origin"],
            c["status"],
        )
    console.print(t)
    console.print(f"{page['total']} case(s)")


def list_policies(
    name: Annotated[str | None, typer.Option(help="only this name's versions")] = None,
    tag: Annotated[str | None, typer.Option(help="only policies with this tag")] = None,
    alias: Annotated[
        str | None, typer.Option(help="champion: every active case's incumbent policy")
    ] = None,
    algorithm: Annotated[str | None, typer.Option()] = None,
    case: Annotated[
        str | None, typer.Option(help="policies whose job filed into this case")
    ] = None,
    job: Annotated[str | None, typer.Option(help="this job's policies")] = None,
    limit: int = 50,
    as_json: JsonOpt = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """List the policy registry, newest first: your own policies and published ones (an admin's:
    all)."""
    with _api(api, key) as client:
        page = client.list_policies(
            limit=limit, name=name, tag=tag, alias=alias, algorithm=algorithm, case=case, job=job
        )
    if as_json:
        print_json(page)
        return
    t = Table(
        "id", "name", "version", "tags", "algorithm", "success %", "case", "aliases", "shared"
    )
    for p in page["items"]:
        sr = p["metrics"].get("success_rate")
        t.add_row(
            p["id"],
            p["name"],
            f"v{p['version']}",
            ", ".join(p["tags"]),
            p["algorithm"],
            f"{sr:.1f}" if isinstance(sr, int | float) else "",
            p.get("case_id") or "",
            ", ".join(p["aliases"]),
            "published" if p["published"] else "",
        )
    console.print(t)
    more = "" if page.get("total_exact", True) else "+"
    console.print(f"{page['total']}{more} policy(ies)")


JobArg = Annotated[str, typer.Argument(help="the job's id (`cogrl jobs` lists them)")]


def status(
    job_id: JobArg,
    as_json: JsonOpt = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """A job's state: its plan, its progress, and its result once it has one."""
    with _api(api, key) as client:
        job = client.get_job(job_id)
    if as_json:
        print_json(job)
        return
    console.print(_plan_line(job), markup=False, highlight=False)
    if job["status"] not in TERMINAL:
        fraction = (job.get("progress") or {}).get("fraction", 0.0)
        console.print(
            f"job {job['id']}: {progress_line(job)}  ({100 * fraction:.0f}% of the budget)",
            markup=False,
            highlight=False,
        )
        return
    _print_result(job)


def cancel(
    job_id: JobArg,
    as_json: JsonOpt = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """Cancel a job: queued restarts at once, running ones at their next progress report."""
    with _api(api, key) as client:
        job = client.cancel(job_id)
    if as_json:
        print_json(job)
        return
    said = "cancelled" if job["status"] == "cancelled" else f"{job['status']}, cancel requested"
    if job["status"] in TERMINAL and job["status"] != "cancelled":
        said = f"already {job['status']}"
    console.print(f"job {job['id']}: {said}", highlight=False)


# The commands worker.cli registers under these names.
COMMANDS: dict[str, Callable[..., None]] = {
    "submit": submit,
    "status": status,
    "cancel": cancel,
    "jobs": list_jobs,
    "cases": list_cases,
    "policies": list_policies,
}
