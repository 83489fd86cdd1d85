"""One recorded validation episode of a run's policy, and its trajectory pictures, as artifacts.

Kept apart from the runner so that a failure to draw never fails a trained run: the caller gets
None and the run finishes without pictures (logged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from sqlalchemy.orm import Session

from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactKind
from learn.training import evaluate, load_policy
from sim.episode import MEDIA_TYPE, save_episode
from sim.evaluation import validation_seeds
from sim.render import FORMATS, trajectory_picture
from sim.spec import ScenarioSpec

log = logging.getLogger("cogrl.worker")


@dataclass
class EpisodeFiles:
    episode: bytes
    pictures: dict[str, bytes]  # "png" / "svg" -> bytes


def record_episode(policy_blob: bytes, spec: ScenarioSpec) -> EpisodeFiles | None:
    """The first validation episode of the policy, recorded and drawn (about a second)."""
    try:
        _, (rec,) = evaluate(load_policy(policy_blob), spec, 1, validation_seeds(1), record=1)
        return EpisodeFiles(
            save_episode(rec), {fmt: trajectory_picture(rec, fmt) for fmt in FORMATS}
        )
    except Exception:
        log.exception("recording an episode failed; the run keeps its result without pictures")
        return None


def store_episode(session: Session, files: EpisodeFiles | None, job_id: str, run_id: str) -> None:
    """Artifacts "episode" and "picture" of the run (found again by run_id, kind and media type)."""
    if files is None:
        return
    artifact_store.save_artifact(
        session,
        kind=ArtifactKind.EPISODE,
        content=files.episode,
        filename=f"episode-{run_id}.npz",
        media_type=MEDIA_TYPE,
        job_id=job_id,
        run_id=run_id,
    )
    for fmt, content in files.pictures.items():
        artifact_store.save_artifact(
            session,
            kind=ArtifactKind.PICTURE,
            content=content,
            filename=f"trajectory-{run_id}.{fmt}",
            media_type=FORMATS[fmt],
            job_id=job_id,
            run_id=run_id,
        )
