"""`cogrl`: run the service's processes and talk to its API from a terminal."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from app.migrate import migrate_database
from app.settings import get_settings
from app.web.job_view import STOP_LABELS, duration, percent
from cogrl.client import TERMINAL, ApiError, Client, Job

cli = typer.Typer(help="cogrl: learns how to learn multi-agent cooperation.", no_args_is_help=True)
console = Console()
ROOT = Path(__file__).resolve().parent.parent

ApiOpt = Annotated[str, typer.Option(envvar="COGRL_API", help="base URL of the API")]
KeyOpt = Annotated[str | None, typer.Option(envvar="COGRL_API_KEY", help="API key (Bearer)")]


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


@cli.command()
def migrate() -> None:
    """Apply the database migrations (creates the SQLite file on the embedded default)."""
    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate_database()
    console.print(f"database at head: {settings.database_url}")


@cli.command()
def serve(
    host: Annotated[str | None, typer.Option()] = None,
    port: Annotated[int | None, typer.Option()] = None,
) -> None:
    """Run the API (uvicorn app.main:app)."""
    import uvicorn

    from app.settings import is_loopback

    settings = get_settings()
    host = host or settings.host
    if settings.auth == "open" and not is_loopback(host):
        console.print(
            f"[red]refusing to serve open access on {host}: bind 127.0.0.1, or create keys and set "
            "COGRL_AUTH=keys[/red]"
        )
        raise typer.Exit(2)
    uvicorn.run("app.main:app", host=host, port=port or settings.port, log_level="info")


def _celery(*args: str) -> list[str]:
    return [sys.executable, "-m", "celery", "-A", "worker.celery_app", *args]


def worker_argv(concurrency: int | None = None, queue: str = "cpu") -> list[str]:
    """A Celery worker on the job queue (`queue` cpu) or the gpu queue beside it (gpu)."""
    settings = get_settings()
    argv = [
        "worker",
        "-Q",
        settings.run_queue(queue),
        "-c",
        str(concurrency or settings.worker_concurrency),
        "--loglevel",
        "INFO",
        "--without-mingle",
        "--without-gossip",
        "-n",
        f"cogrl-%h-{os.getpid()}",
    ]
    return _celery(*argv)


def beat_argv() -> list[str]:
    """Beat, embedded in a one-process worker that runs the housekeeping queue: the reaper never
    waits behind training. Two of them are safe (app.self_learning.schedule claims each tick once)."""
    settings = get_settings()
    schedule = settings.data_dir.resolve() / "celerybeat-schedule"
    return _celery(
        "worker",
        "-B",
        "-s",
        str(schedule),
        "-Q",
        settings.housekeeping_queue,
        "--pool",
        "solo",
        "--loglevel",
        "INFO",
        "--without-mingle",
        "--without-gossip",
        "-n",
        f"cogrl-beat-%h-{os.getpid()}",
    )


def worker_device(queue: str, device: str | None) -> str:
    """The torch device a worker trains on: --device, else COGRL_DEVICE, else cuda on the gpu
    queue and cpu on the job queue."""
    return device or os.environ.get("COGRL_DEVICE") or ("cuda" if queue == "gpu" else "cpu")


@cli.command()
def worker(
    concurrency: Annotated[int | None, typer.Option("-c")] = None,
    queue: Annotated[
        str,
        typer.Option(
            "--queue",
            "-Q",
            help="cpu: the job queue (COGRL_QUEUE); gpu: <COGRL_QUEUE>-gpu, the runs of jobs on "
            "device gpu",
        ),
    ] = "cpu",
    device: Annotated[
        str | None,
        typer.Option(
            help="torch device to train on: cpu, cuda, cuda:N (default COGRL_DEVICE, else cuda "
            "with --queue gpu and cpu without)"
        ),
    ] = None,
) -> None:
    """Run a Celery worker on the job queue, or with --queue gpu on the gpu queue."""
    from app.settings import Settings
    from learn.common import InvalidDevice, resolve_device

    if queue not in ("cpu", "gpu"):
        console.print(f"[red]--queue must be cpu or gpu, got {queue!r}[/red]")
        raise typer.Exit(2)
    os.environ["COGRL_DEVICE"] = worker_device(queue, device)
    try:  # the form (COGRL_DEVICE's rule), then whether this machine has it, before Celery starts
        resolve_device(Settings().device)
    except (ValueError, InvalidDevice) as exc:
        console.print(f"[red]{exc}[/red]", highlight=False)
        raise typer.Exit(2) from None
    os.execv(sys.executable, worker_argv(concurrency, queue))


@cli.command()
def beat() -> None:
    """Run beat and the housekeeping queue (the reaper, the self-learning schedule)."""
    os.execv(sys.executable, beat_argv())


keys_cli = typer.Typer(
    help="API keys: shown once when created, stored only as hashes.", no_args_is_help=True
)
cli.add_typer(keys_cli, name="keys")


@keys_cli.command("create")
def keys_create(
    scope: Annotated[str, typer.Option(help="read | submit | admin")],
    name: Annotated[str, typer.Option(help="a label, e.g. who holds it")] = "",
) -> None:
    """Create a key and print it once (it cannot be shown again)."""
    from app.auth import keys
    from app.db import session_factory

    if scope not in keys.SCOPES:
        console.print(f"[red]--scope must be one of {', '.join(keys.SCOPES)}[/red]")
        raise typer.Exit(2)
    with session_factory()() as session, session.begin():
        issued = keys.create_key(session, scope=scope, name=name)
    console.print(
        f"key {issued.id} ({issued.scope}) created; store it now, it is not shown again:",
        highlight=False,
    )
    print(issued.key)


@keys_cli.command("list")
def keys_list() -> None:
    """List keys (ids, scopes, names, last use); never the keys themselves."""
    from app.auth import keys
    from app.db import session_factory

    with session_factory()() as session:
        rows = keys.list_keys(session)
    t = Table("id", "scope", "name", "created", "last used", "revoked")
    for r in rows:
        t.add_row(
            r.id,
            r.scope,
            r.name,
            f"{r.created_at:%Y-%m-%d %H:%M}",
            f"{r.last_used_at:%Y-%m-%d %H:%M}" if r.last_used_at else "",
            f"{r.revoked_at:%Y-%m-%d %H:%M}" if r.revoked_at else "",
        )
    console.print(t)


@keys_cli.command("revoke")
def keys_revoke(
    key_id: Annotated[str, typer.Argument(help="the id `cogrl keys list` shows")],
) -> None:
    """Revoke a key: its requests and sessions are refused from now on."""
    from app.auth import keys
    from app.db import session_factory

    with session_factory()() as session, session.begin():
        ok = keys.revoke_key(session, key_id)
    if not ok:
        console.print(f"[red]no live key {key_id}[/red]")
        raise typer.Exit(1)
    console.print(f"key {key_id} revoked")


@cli.command()
def up() -> None:
    """Migrate, then run the API, one worker and beat together; Ctrl-C stops all three."""
    settings = get_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate_database()
    procs = {
        "api": subprocess.Popen(
            [
                sys.executable,
                "-m",
                "uvicorn",
                "app.main:app",
                "--host",
                settings.host,
                "--port",
                str(settings.port),
            ]
        ),
        "worker": subprocess.Popen(worker_argv()),
        "beat": subprocess.Popen(beat_argv()),
    }
    url = f"http://{settings.host}:{settings.port}"
    console.print(f"[bold]cogrl[/bold] is starting: API {url}  (docs {url}/docs, dashboard {url}/)")
    if settings.auth == "open":
        console.print(
            f"[yellow]open access: no API key needed, for clients on {settings.host} only[/yellow]"
        )
    console.print(
        f"data in {settings.data_dir.resolve()}  database {settings.database_url}  broker {settings.broker_url}"
    )
    console.print("Ctrl-C stops the API, the worker and beat.")
    stopping = False

    def stop(*_: object) -> None:
        nonlocal stopping
        stopping = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        while not stopping:
            for name, p in procs.items():
                if p.poll() is not None:
                    console.print(
                        f"[red]{name} exited with {p.returncode}; stopping the rest[/red]"
                    )
                    stopping = True
            time.sleep(0.5)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 20
        for p in procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
        console.print("stopped.")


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


@cli.command()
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
    wait: Annotated[bool, typer.Option(help="wait with a progress bar")] = True,
    poll_s: Annotated[float, typer.Option("--poll", help="seconds between progress polls")] = 1.0,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """Submit a job and (by default) wait for it with a progress bar."""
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
        job = client.submit(body, env_steps=env_steps, target=goal)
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


@cli.command("jobs")
def list_jobs(
    limit: int = 20,
    status: Annotated[str | None, typer.Option(help="queued, running, succeeded, ...")] = None,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """List jobs, newest first."""
    with _api(api, key) as client:
        page = client.list_jobs(limit=limit, status=status)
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


@cli.command("cases")
def list_cases(limit: int = 50, api: ApiOpt = "http://127.0.0.1:8000", key: KeyOpt = None) -> None:
    """List the case library."""
    with _api(api, key) as client:
        page = client.list_cases(limit=limit)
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


@cli.command("export")
def export_policy(
    policy_id: Annotated[str | None, typer.Argument(help="the policy to download")] = None,
    format: Annotated[str, typer.Option("--format", "-f", help="onnx | torchscript")] = "onnx",
    out: Annotated[
        Path | None, typer.Option("--output", "-o", help="file to write (default policy-ID.onnx)")
    ] = None,
    all_: Annotated[
        bool,
        typer.Option(
            "--all", help="write the files of every policy that lacks them, here, into the database"
        ),
    ] = False,
    database_url: Annotated[
        str | None,
        typer.Option("--database-url", help="with --all: database instead of DATABASE_URL"),
    ] = None,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """Download a policy as ONNX (or TorchScript) through the API; or, with --all, convert every
    policy made before exports existed, in this process (it needs torch, as a worker does)."""
    if all_:
        if policy_id is not None:
            raise typer.BadParameter("give a policy id or --all, not both")
        _export_all(database_url)
        return
    if policy_id is None:
        raise typer.BadParameter("give a policy id (or --all)")
    if format not in ("onnx", "torchscript"):
        raise typer.BadParameter(f"--format must be onnx or torchscript, got {format!r}")
    path = out or Path(f"policy-{policy_id}.{'onnx' if format == 'onnx' else 'torchscript.pt'}")
    with _api(api, key) as client:
        content = client.export(policy_id, format=format, to=path)  # type: ignore[arg-type]
    console.print(f"wrote {path} ({len(content):,} bytes, {format})")


@cli.command("publish")
def publish_policy(
    policy_id: Annotated[str, typer.Argument(help="the policy to share with every key")],
    withdraw: Annotated[
        bool, typer.Option("--withdraw", help="make it its owner's again instead")
    ] = False,
    api: ApiOpt = "http://127.0.0.1:8000",
    key: KeyOpt = None,
) -> None:
    """Publish a policy (admin): every key may then read it and start jobs from it."""
    with _api(api, key) as client:
        p = client.unpublish_policy(policy_id) if withdraw else client.publish_policy(policy_id)
    state = f"published {p['published_at']}" if p["published"] else "private to its owner"
    console.print(f"policy {p['id']}: {state}", highlight=False)


def _export_all(database_url: str | None) -> None:
    import torch
    from sqlalchemy import select
    from sqlalchemy.orm import Session

    from app.db import engine_for
    from app.models import PolicyRecord
    from worker.export import convert_policy

    torch.set_num_threads(get_settings().cores())  # as a worker process does (worker/celery_app.py)
    counts: dict[str, int] = {}
    engine = engine_for(database_url or get_settings().database_url)
    with Session(engine, expire_on_commit=False) as session:
        ids = list(session.scalars(select(PolicyRecord.id).order_by(PolicyRecord.created_at)))
    for policy_id in ids:  # one transaction per policy: an interrupted run keeps what it made
        with Session(engine, expire_on_commit=False) as session, session.begin():
            policy = session.get(PolicyRecord, policy_id)
            assert policy is not None  # its id was listed above, and nothing deletes policies
            outcome = convert_policy(session, policy)
        counts[outcome] = counts.get(outcome, 0) + 1
        if outcome != "present":
            console.print(f"policy {policy_id}: {outcome}")
    console.print(
        f"{len(ids)} policies: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        if ids
        else "no policies"
    )


from worker.cli_library import library as _library  # noqa: E402  (the `cogrl library` sub-commands)
from worker.cli_policies import convert_policies as _convert_policies  # noqa: E402

cli.add_typer(_library, name="library")
cli.command("convert-policies")(_convert_policies)


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
