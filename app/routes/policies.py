"""Trained policies and their weights."""

from __future__ import annotations

from fastapi import APIRouter, Response

from app.deps import SessionDep
from app.errors import not_found
from app.models import Artifact, Policy

router = APIRouter(prefix="/v1/policies", tags=["policies"])


def _policy(session: SessionDep, policy_id: str) -> Policy:
    policy = session.get(Policy, policy_id) if len(policy_id) <= 64 else None
    if policy is None:
        raise not_found("policy", policy_id)
    return policy


@router.get("/{policy_id}", operation_id="get_policy")
def get_policy(policy_id: str, session: SessionDep) -> dict:
    p = _policy(session, policy_id)
    return {"id": p.id, "job_id": p.job_id, "run_id": p.run_id, "spec_id": p.spec_id, "algorithm": p.algorithm,
            "hyperparameters": p.hyperparameters, "metrics": p.metrics, "created_at": p.created_at,
            "checkpoint_url": f"/v1/policies/{p.id}/checkpoint"}


@router.get("/{policy_id}/checkpoint", operation_id="download_policy_checkpoint",
            responses={200: {"content": {"application/octet-stream": {}}}})
def download_checkpoint(policy_id: str, session: SessionDep) -> Response:
    """The trained weights (torch.save format; load with worker.algorithms.load_policy)."""
    art = session.get(Artifact, _policy(session, policy_id).artifact_id)
    if art is None:
        raise not_found("checkpoint of policy", policy_id)
    return Response(art.content, media_type=art.media_type,
                    headers={"Content-Disposition": f'attachment; filename="{art.filename}"', "ETag": art.sha256})
