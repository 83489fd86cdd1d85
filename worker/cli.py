"""`cogrl`: run the service's processes and talk to its API from a terminal."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from app.migrate import migrate_database
from app.settings import get_settings
from worker import cli_api
from worker.cli_api import ApiOpt, JsonOpt, KeyOpt, _api, print_json

cli = typer.Typer(help="cogrl: learns how to learn multi-agent cooperation.", no_args_is_help=True)
console = Console()


def _version(asked: bool) -> None:
    if asked:
        typer.echo(f"cogrl {metadata.version('cogrl')}")
        raise typer.Exit()


@cli.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True, help="print the version"),
    ] = False,
) -> None:
    """cogrl: learns how to learn multi-agent cooperation."""


for _name, _command in cli_api.COMMANDS.items():
    cli.command(_name)(_command)
ROOT = Path(__file__).resolve().parent.parent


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
    processes: Annotated[
        int | None,
        typer.Option(min=1, max=32, help="API processes (default COGRL_API_PROCESSES, 1)"),
    ] = None,
) -> None:
    """Run the API (uvicorn app.main:app), in one process or several sharing the port."""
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
    processes = processes or settings.api_processes
    if processes > 1 and settings.rate_limit_backend.startswith("memory://"):
        console.print(
            f"[yellow]{processes} API processes with the in-process rate limiter: each counts its "
            "own requests (set COGRL_RATE_LIMIT_URL to a Redis to share the count)[/yellow]"
        )
    uvicorn.run(
        "app.main:app",
        host=host,
        port=port or settings.port,
        log_level="info",
        workers=processes if processes > 1 else None,
    )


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
def keys_list(as_json: JsonOpt = False) -> None:
    """List keys (ids, scopes, names, last use); never the keys themselves."""
    from app.auth import keys
    from app.db import session_factory

    with session_factory()() as session:
        rows = keys.list_keys(session)
    if as_json:
        print_json(
            [
                {
                    "id": r.id,
                    "scope": r.scope,
                    "name": r.name,
                    "created_at": r.created_at.isoformat(),
                    "last_used_at": r.last_used_at.isoformat() if r.last_used_at else None,
                    "revoked_at": r.revoked_at.isoformat() if r.revoked_at else None,
                }
                for r in rows
            ]
        )
        return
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
    """Revoke a key: its requests and sessions are refused from now on (where the rate limit
    counts in Redis; elsewhere within COGRL_KEY_CACHE_S)."""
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
        content = client.export(policy_id, format=format, to=path)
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


from worker.cli_artifacts import artifacts as _artifacts  # noqa: E402  (`cogrl artifacts ...`)
from worker.cli_library import library as _library  # noqa: E402  (the `cogrl library` sub-commands)
from worker.cli_policies import convert_policies as _convert_policies  # noqa: E402

cli.add_typer(_library, name="library")
cli.add_typer(_artifacts, name="artifacts")
cli.command("convert-policies")(_convert_policies)


def main() -> None:
    cli()


if __name__ == "__main__":
    main()
