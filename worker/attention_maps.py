"""CBAM's spatial attention over one agent's view at a few steps of a test episode.

At the end of a run whose policy has CBAM (crl_cbam with use_cbam on), one episode on the first
test seed is played greedily; after each forward the spatial gate's map of agent 0 is read
(`QPolicy.last_spatial_attention`, the (G, G) map CBAM multiplies the features by) beside that agent's
egocentric grid, and a few evenly spaced steps are kept. Stored as an artifact of the run
("attention", JSON, `cogrl-attention/1`) and served by GET /v1/policies/{id}/attention.

Like the recording, a failure here never fails a trained run: the caller gets None (logged).
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactKind
from learn.training import evaluate, load_policy
from sim.evaluation import test_seeds
from sim.observation import CHANNELS, Obs
from sim.spec import ScenarioSpec
from sim.state import State

log = logging.getLogger("cogrl.worker")
FORMAT = "cogrl-attention/1"
MEDIA_TYPE = "application/json"
STEPS = 4  # steps kept: the first, the last and evenly between


class _Watched:
    """The policy unchanged, noting one agent's attention and view at every step it acts: the
    episode itself is the evaluation protocol's (one forward pass per step)."""

    def __init__(self, policy: Any, agent: int) -> None:
        self.policy, self.agent = policy, agent
        self.frames: list[tuple[np.ndarray, np.ndarray]] = []

    def reset(self, batch_size: int) -> None:
        self.policy.reset(batch_size)

    def act(self, obs: Obs, state: State | None = None) -> np.ndarray:
        actions = self.policy.act(obs, state)
        att = self.policy.last_spatial_attention(obs)
        if att is not None:  # None: use_cbam off
            self.frames.append((att[0, self.agent].copy(), obs.grid[0, self.agent].copy()))
        return actions


def attention_maps(
    policy_blob: bytes, spec: ScenarioSpec, agent: int = 0, steps: int = STEPS
) -> bytes | None:
    """The JSON document, or None when the policy has no spatial attention (or drawing failed)."""
    try:
        policy = load_policy(policy_blob)
        if not hasattr(policy, "last_spatial_attention"):
            return None
        seed = test_seeds(1)[0]
        watched = _Watched(policy, agent)
        evaluate(watched, spec, 1, [seed])
        frames = watched.frames
        if not frames:
            return None
        keep = sorted(
            {int(i) for i in np.linspace(0, len(frames) - 1, min(steps, len(frames))).round()}
        )
        doc = {
            "format": FORMAT,
            "agent": agent,
            "seed": seed,
            "episode_steps": len(frames),
            "grid": int(frames[0][0].shape[-1]),
            "channels": list(CHANNELS),
            "note": "row 0 is the southmost row (+y up), column 0 the westmost; the agent sits on the centre cell",
            "steps": [
                {
                    "t": t,
                    "attention": np.round(frames[t][0].astype(np.float64), 4).tolist(),
                    "view": {
                        name: np.round(frames[t][1][c].astype(np.float64), 3).tolist()
                        for c, name in enumerate(CHANNELS)
                    },
                }
                for t in keep
            ],
        }
        return json.dumps(doc, separators=(",", ":")).encode()
    except Exception:
        log.exception("computing attention maps failed; the run keeps its result without them")
        return None


def store_attention(session: Session, content: bytes | None, job_id: str, run_id: str) -> None:
    """Artifact "attention" of the run (found again by run_id and kind)."""
    if content is None:
        return
    artifact_store.save_artifact(
        session,
        kind=ArtifactKind.ATTENTION,
        content=content,
        filename=f"attention-{run_id}.json",
        media_type=MEDIA_TYPE,
        job_id=job_id,
        run_id=run_id,
    )
