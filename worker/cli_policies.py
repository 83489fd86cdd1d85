"""`cogrl convert-policies`: the pickled policy files of before, rewritten once as safetensors.

Policies trained before `cogrl-policy/2` are torch.save pickles. Nothing else reads them any more
(learn.files); this command reads each once with torch's weights-only unpickler and rewrites it in
place, in the artifact store or beside a downloaded file. A file that cannot be read that way is left as
it is and named, and the command exits 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.artifacts.service import (
    ArtifactKind,
    artifact_bytes,
    delete_artifacts,
    rewrite_artifact,
)
from app.models import Artifact
from worker.cli_library import UrlOpt  # the --database-url of every database command

# learn.files (torch) is imported where a conversion runs: every `cogrl` command imports this
# module, and `cogrl serve` must not load torch into the API process.
console = Console(stderr=True, soft_wrap=True)  # a refusal is one line, to grep
CONVERTED, CURRENT, REFUSED = "converted", "current", "refused"


def convert_artifact(session: Session, art: Artifact) -> str:
    """Rewrite one stored policy artifact in place: 'converted', 'current' (already safetensors)
    or FileRefused naming the artifact. Idempotent."""
    from learn.files import convert_pickled_policy, is_pickle

    old = artifact_bytes(art)
    if not is_pickle(old):
        return CURRENT
    blob = convert_pickled_policy(old, f"policy artifact {art.id} (run {art.run_id})")
    # Into the artifact store under a new key; the old bytes go once this commits.
    rewrite_artifact(session, art, blob, f"{Path(art.filename).stem}.safetensors")
    # An export failure recorded for the old file (it was refused as a pickle) no longer holds:
    # removed, the next export request or `cogrl export --all` tries the new file.
    delete_artifacts(
        session,
        session.scalars(
            select(Artifact).where(
                Artifact.run_id == art.run_id, Artifact.kind == ArtifactKind.EXPORT_ERROR
            )
        ).all(),
    )
    return CONVERTED


def convert_database(database_url: str | None) -> dict[str, int]:
    """Every stored policy artifact, one transaction each, so an interrupted run keeps what it
    converted; the counts per outcome."""
    from app.db import engine_for
    from app.settings import get_settings
    from learn.files import FileRefused

    engine = engine_for(database_url or get_settings().database_url)
    with Session(engine) as session:
        ids = list(
            session.scalars(
                select(Artifact.id)
                .where(Artifact.kind == ArtifactKind.POLICY)
                .order_by(Artifact.created_at)
            )
        )
    counts = {CONVERTED: 0, CURRENT: 0, REFUSED: 0}
    for art_id in ids:
        with Session(engine) as session, session.begin():
            art = session.get(Artifact, art_id)
            if art is None:  # deleted with its job since it was listed
                continue
            try:
                outcome = convert_artifact(session, art)
            except FileRefused as exc:
                console.print(f"refused: {exc}", highlight=False)
                outcome = REFUSED
        counts[outcome] += 1
        if outcome == CONVERTED:
            console.print(f"policy artifact {art_id}: converted", highlight=False)
    return counts


def convert_file(path: Path) -> Path | None:
    """A downloaded policy file: its safetensors copy beside it (the original is kept), or None
    when it is one already."""
    from learn.files import convert_pickled_policy, is_pickle

    blob = path.read_bytes()
    if not is_pickle(blob):
        return None
    target = path.with_suffix(".safetensors")
    target.write_bytes(convert_pickled_policy(blob, str(path)))
    return target


def convert_policies(
    files: Annotated[
        list[Path] | None,
        typer.Argument(help="downloaded policy files to convert (default: the database's)"),
    ] = None,
    database_url: UrlOpt = None,
) -> None:
    """Rewrite policies saved before safetensors (pickles) once: every stored one, or FILES."""
    from learn.files import FileRefused

    refused = 0
    if files:
        for path in files:
            try:
                target = convert_file(path)
            except (FileRefused, OSError) as exc:
                console.print(f"refused: {exc}", highlight=False)
                refused += 1
                continue
            note = f"wrote {target}" if target else "already safetensors"
            console.print(f"{path}: {note}", highlight=False)
    else:
        counts = convert_database(database_url)
        refused = counts[REFUSED]
        console.print(", ".join(f"{v} {k}" for k, v in counts.items()) + " policy artifact(s)")
    if refused:
        raise typer.Exit(1)
