"""`cogrl library ...`: move a case library between deployments and seed a starting one."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, TextIO

import typer
from rich.console import Console
from rich.table import Table
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.library import exchange
from app.models import TERMINAL, Job
from learn import registry

library = typer.Typer(help="Export, import and seed the case library.", no_args_is_help=True)
console = Console(stderr=True)
UrlOpt = Annotated[
    str | None, typer.Option("--database-url", help="database to use instead of DATABASE_URL")
]


@contextmanager
def _session(url: str | None) -> Iterator[Session]:
    """One transaction: committed when the command succeeds, rolled back when it fails."""
    from app.db import engine_for
    from app.settings import get_settings

    with Session(engine_for(url or get_settings().database_url), expire_on_commit=False) as session:
        with session.begin():
            yield session


@library.command("export")
def export(
    path: Annotated[str, typer.Argument(help="file to write, or - for stdout")] = "-",
    with_weights: Annotated[
        bool,
        typer.Option(
            "--with-weights",
            help="each case's incumbent policy too: its file (base64) and the file's sha256",
        ),
    ] = False,
    database_url: UrlOpt = None,
) -> None:
    """Write every case with its spec, result history and audit trail as JSON lines."""
    try:
        with _session(database_url) as session, _output(path) as out:
            lines = exchange.export_lines(session, with_weights=with_weights)
            first = next(lines)
            out.write(first + "\n")
            for line in lines:  # written as made: with weights, one policy file at a time
                out.write(line + "\n")
    except exchange.ExportError as exc:
        console.print(f"{exc}", style="red", markup=False)
        raise typer.Exit(1) from exc
    header = json.loads(first)
    weights = f" and {header['policies']} policy file(s)" if with_weights else ""
    console.print(
        f"exported {header['cases']} case(s){weights}" + ("" if path == "-" else f" to {path}")
    )


@contextmanager
def _output(path: str) -> Iterator[TextIO]:
    """stdout for "-", else the file (left partly written if the export fails)."""
    if path == "-":
        yield sys.stdout
        return
    with Path(path).open("w") as f:
        yield f


@library.command("import")
def import_(
    path: Annotated[
        Path,
        typer.Argument(
            help="a file written by `cogrl library export`", exists=True, dir_okay=False
        ),
    ],
    source: Annotated[
        str | None, typer.Option(help="where it came from, for the audit trail")
    ] = None,
    database_url: UrlOpt = None,
) -> None:
    """Add the file's cases (origin 'imported'); a spec that already has a case here is left alone."""
    try:
        with _session(database_url) as session, path.open() as f:
            counts = exchange.import_lines(session, f, actor="cli", source=source or path.name)
    except (exchange.LibraryFileError, UnicodeDecodeError) as exc:
        # Printed as text, not markup: the message quotes the file, whose brackets are not rich's.
        console.print(f"{path}: {exc}; nothing was imported", style="red", markup=False)
        raise typer.Exit(1) from exc
    weights = f" and {counts['policies']} policy file(s)" if counts["policies"] else ""
    console.print(
        f"imported {counts['imported']} case(s) with {counts['results']} result(s){weights}; "
        f"{counts['existing']} already had a case here"
    )


@library.command("seed")
def seed(
    preset: Annotated[
        list[str] | None,
        typer.Option(help="a preset to train on (repeat); default: the paper's four"),
    ] = None,
    algorithm: Annotated[
        list[str] | None, typer.Option(help="an algorithm (repeat); default: every registered one")
    ] = None,
    env_steps: Annotated[int, typer.Option(min=100, help="env steps per restart")] = 50_000,
    restarts: Annotated[int, typer.Option(min=1, help="restarts per job")] = 3,
    eval_episodes: Annotated[int, typer.Option(min=1)] = 30,
    inline: Annotated[
        bool,
        typer.Option(
            help="train in this process (the worker's code path) instead of on the workers"
        ),
    ] = False,
    timeout: Annotated[float, typer.Option(help="seconds to wait for the workers")] = 7 * 86400,
) -> None:
    """Build a starting library by training on the presets: real jobs (purpose 'seed'), nothing shipped."""
    from app.db import session_factory
    from app.jobs.service import seed_jobs, send_runs
    from sim.spec import PRESETS

    names = preset or list(exchange.PAPER_PRESETS)
    algos = algorithm or list(registry.ALGORITHMS)
    for bad in [n for n in names if n not in PRESETS] + [
        a for a in algos if a not in registry.ALGORITHMS
    ]:
        console.print(f"[red]unknown preset or algorithm {bad!r}[/red]")
        raise typer.Exit(2)
    with session_factory()() as session:
        created = seed_jobs(
            session,
            presets=names,
            algorithms=algos,
            env_steps=env_steps,
            restarts=restarts,
            eval_episodes=eval_episodes,
        )
        session.commit()
        job_ids = [j.id for j in created]
        run_ids = [r.id for j in created for r in j.runs]
        console.print(f"{len(job_ids)} seed job(s), {len(run_ids)} run(s) of {env_steps} env steps")
        if inline:
            import torch

            from app.settings import get_settings
            from worker.runner import run_training

            torch.set_num_threads(
                get_settings().cores()
            )  # as a worker process does (worker/celery_app.py)

            for i, run_id in enumerate(run_ids, 1):
                console.print(f"run {i}/{len(run_ids)}: {run_training(run_id)}")
        else:
            send_runs(session, run_ids)
            deadline = time.monotonic() + timeout
            said: tuple[int, float] = (-1, 0.0)
            while time.monotonic() < deadline:
                session.expire_all()
                left = session.scalars(
                    select(Job.id).where(Job.id.in_(job_ids), Job.status.not_in(TERMINAL))
                ).all()
                if not left:
                    break
                # Said when the count moves, else every five minutes: seeding takes hours.
                if len(left) != said[0] or time.monotonic() - said[1] > 300:
                    console.print(f"waiting for {len(left)} job(s) on the workers...")
                    said = (len(left), time.monotonic())
                time.sleep(10)
        session.expire_all()
        _print_seeded(session.scalars(select(Job).where(Job.id.in_(job_ids))).all())


def _print_seeded(rows: Sequence[Job]) -> None:
    t = Table("preset scenario", "algorithm", "status", "success %", "case", "outcome")
    for j in rows:
        b, res = j.spec.body, j.result or {}
        sr = ((res.get("aggregate") or {}).get("success_rate") or {}).get("mean")
        case = res.get("case") or {}
        t.add_row(
            f"{b['kind']} n={b['n_agents']} m={b['n_landmarks']} L={b['map_size']}",
            j.algorithm,
            j.status,
            f"{sr:.1f}" if sr is not None else "",
            case.get("id") or "",
            case.get("outcome") or (j.error or ""),
        )
    Console().print(t)
