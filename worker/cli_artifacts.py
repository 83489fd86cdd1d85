"""`cogrl artifacts ...`: the artifact store's chores. `migrate` moves the bytes of rows written
before the store into it (`--reverse` brings them back, before a downgrade below migration
0013); `prune` applies the retention rules (app/artifacts/retention.py) now, as beat does."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Console
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from app.artifacts import moving
from app.artifacts.store import StoreError, get_store
from worker.cli_library import UrlOpt  # the --database-url of every database command

artifacts = typer.Typer(
    help="The artifact store: move the bytes of older rows into it, prune.", no_args_is_help=True
)
console = Console(stderr=True, soft_wrap=True)


def _engine(url: str | None) -> Engine:
    from app.db import engine_for
    from app.settings import get_settings

    return engine_for(url or get_settings().database_url)


@artifacts.command("migrate")
def migrate(
    batch: Annotated[int, typer.Option(min=1, max=10_000, help="rows per transaction")] = 100,
    reverse: Annotated[
        bool,
        typer.Option(
            "--reverse", help="bring the bytes back into the rows (stop the workers first)"
        ),
    ] = False,
    database_url: UrlOpt = None,
) -> None:
    """Move every artifact's bytes from PostgreSQL into the store, a batch per transaction;
    resumable: a re-run goes on where one stopped."""
    engine = _engine(database_url)
    console.print(
        f"{'from' if reverse else 'into'} {get_store()!r}, {batch} row(s) per transaction",
        highlight=False,
    )
    moved = size = 0
    refused: list[str] = []
    after: str | None = None
    while True:
        try:
            with Session(engine, expire_on_commit=False) as session:
                with session.begin():
                    if reverse:
                        done, keys = moving.to_rows(session, batch, after)
                    else:
                        done, keys = moving.to_store(session, batch, after), []
        except StoreError as exc:
            console.print(
                f"the artifact store failed: {exc}; {moved} artifact(s) were moved, the batch "
                "under way was not (its rows are as they were): run the command again to go on",
                style="red",
                highlight=False,
            )
            raise typer.Exit(1) from exc
        # Committed: the objects the rows no longer name can go.
        for key in keys:
            get_store().delete(key)
        moved, size, after = moved + done.moved, size + done.bytes, done.last_id
        refused += done.refused
        for line in done.refused:
            console.print(f"refused: {line}", highlight=False)
        if done.moved:
            console.print(f"{moved} artifact(s), {size / 2**20:.1f} MiB moved", highlight=False)
        if done.last_id is None:
            break
    where = "the rows" if reverse else "the artifact store"
    console.print(
        f"done: {moved} artifact(s) ({size / 2**20:.1f} MiB) moved into {where}"
        + (f"; {len(refused)} refused and left as they were" if refused else ""),
        highlight=False,
    )
    if refused:
        raise typer.Exit(1)


@artifacts.command("prune")
def prune(
    days: Annotated[
        float | None,
        typer.Option(
            min=0.0, help="recordings of jobs older than this go (default COGRL_RETENTION_DAYS)"
        ),
    ] = None,
    database_url: UrlOpt = None,
) -> None:
    """Delete what the store no longer keeps: finished runs' checkpoints, and with a retention
    (--days or COGRL_RETENTION_DAYS) old jobs' episodes, pictures and attention maps that no
    case points to. Policies are kept."""
    from app.artifacts import retention
    from app.settings import get_settings

    keep_days = days if days is not None else get_settings().retention_days
    with Session(_engine(database_url), expire_on_commit=False) as session:
        counts = retention.prune(session, retention_days=keep_days)
    size = counts.pop("bytes")
    console.print(
        "pruned "
        + ", ".join(f"{n} {kind}" for kind, n in counts.items())
        + f" ({size / 2**20:.1f} MiB)"
        + ("" if keep_days is not None else "; recordings kept (no retention set)"),
        highlight=False,
    )
