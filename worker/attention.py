"""CBAM's spatial attention over one agent's view at a few steps of a test episode.

At the end of a run whose policy has CBAM (crl_cbam with use_cbam on), one episode on the first
test seed is played greedily; after each forward the spatial gate's map of agent 0 is read
(`QPolicy.spatial_attention`, the (G, G) map CBAM multiplies the features by) beside that agent's
egocentric grid, and a few evenly spaced steps are kept. Stored as an artifact of the run
("attention", JSON, `cogrl-attention/1`) and served by GET /v1/policies/{id}/attention.

Like the recording, a failure here never fails a trained run: the caller gets None (logged).
"""

from __future__ import annotations

import json
import logging

import numpy as np
from sqlalchemy.orm import Session

from app import jobs
from sim.evaluation import test_seeds
from sim.observation import CHANNELS
from sim.spec import ScenarioSpec
from sim.world import World
from worker.algorithms import load_policy

log = logging.getLogger("cogrl.worker")
FORMAT = "cogrl-attention/1"
MEDIA_TYPE = "application/json"
STEPS = 4  # steps kept: the first, the last and evenly between


def attention_maps(policy_blob: bytes, spec: ScenarioSpec, agent: int = 0, steps: int = STEPS) -> bytes | None:
    """The JSON document, or None when the policy has no spatial attention (or drawing failed)."""
    try:
        policy = load_policy(policy_blob)
        read = getattr(policy, "spatial_attention", None)
        if read is None:
            return None
        seed = test_seeds(1)[0]
        world = World(spec, 1, seed=0, auto_reset=False)
        obs = world.reset([seed])
        policy.reset(1)
        frames: list[tuple[int, np.ndarray, np.ndarray]] = []
        for t in range(spec.max_steps):
            att = read(obs)
            if att is None:  # use_cbam off
                return None
            frames.append((t, att[0, agent].copy(), obs.grid[0, agent].copy()))
            out = world.step(np.asarray(policy.act(obs, world.state)))
            obs = out.obs
            if bool(out.done[0]):
                break
        keep = sorted({int(i) for i in np.linspace(0, len(frames) - 1, min(steps, len(frames))).round()})
        doc = {
            "format": FORMAT, "agent": agent, "seed": seed, "episode_steps": len(frames),
            "grid": int(frames[0][1].shape[-1]), "channels": list(CHANNELS),
            "note": "row 0 is the southmost row (+y up), column 0 the westmost; the agent sits on the centre cell",
            "steps": [
                {"t": t, "attention": np.round(a.astype(np.float64), 4).tolist(),
                 "view": {name: np.round(grid[c].astype(np.float64), 3).tolist() for c, name in enumerate(CHANNELS)}}
                for t, a, grid in (frames[i] for i in keep)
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
    jobs.save_artifact(session, kind="attention", content=content, filename=f"attention-{run_id}.json",
                       media_type=MEDIA_TYPE, job_id=job_id, run_id=run_id)
