"""A recorded episode as a small file: what the API serves and what the pictures are drawn from.

Format `cogrl-episode/1`, a NumPy .npz archive (zip, deflate), read with `allow_pickle=False`:

| entry       | dtype   | shape        | meaning                                                      |
|-------------|---------|--------------|--------------------------------------------------------------|
| `format`    | str     | ()           | "cogrl-episode/1"                                            |
| `spec`      | str     | ()           | the ScenarioSpec as JSON (sim.spec.ScenarioSpec.from_dict)   |
| `pos_mm`    | int16   | (T + 1, n, 2)| agent centres at the start and after each step, millimetres  |
| `actions`   | int8    | (T, n)       | actions taken (0 stay, 1 +x, 2 -x, 3 +y, 4 -y)              |
| `landmarks` | float32 | (m, 2)       | landmark centres, metres                                     |
| `obstacles` | float32 | (L, 2)       | obstacle centres, metres                                     |
| `slots`     | float32 | (n, 2)       | ring slots at the last step, metres                          |
| `success`   | bool    | ()           | whether the episode ended in success                         |

Positions in whole millimetres (int16 holds +-32.767 m, beyond the largest 20 m map) keep an
80-step, 15-agent episode at ~5 kB; half a millimetre is far below anything a picture shows or
the 0.1 m success threshold cares about.
"""

from __future__ import annotations

import io
import json

import numpy as np

from sim.evaluation import Recording
from sim.spec import ScenarioSpec

EPISODE_FORMAT = "cogrl-episode/1"
MEDIA_TYPE = "application/x-npz"


def save_episode(rec: Recording) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        format=np.array(EPISODE_FORMAT),
        spec=np.array(json.dumps(rec.spec.to_dict(), sort_keys=True)),
        pos_mm=np.round(np.asarray(rec.pos) * 1000.0).astype(np.int16),
        actions=np.asarray(rec.actions).astype(np.int8),
        landmarks=np.asarray(rec.landmarks, dtype=np.float32),
        obstacles=np.asarray(rec.obstacles, dtype=np.float32).reshape(-1, 2),
        slots=np.asarray(rec.slots, dtype=np.float32),
        success=np.array(bool(rec.success)),
    )
    return buf.getvalue()


def load_episode(blob: bytes) -> Recording:
    with np.load(io.BytesIO(blob), allow_pickle=False) as f:
        if "format" not in f.files or str(f["format"]) != EPISODE_FORMAT:
            raise ValueError(f"not a {EPISODE_FORMAT} file")
        return Recording(
            spec=ScenarioSpec.from_dict(json.loads(str(f["spec"]))),
            pos=f["pos_mm"].astype(np.float64) / 1000.0,
            landmarks=f["landmarks"].astype(np.float64),
            obstacles=f["obstacles"].astype(np.float64),
            slots=f["slots"].astype(np.float64),
            actions=f["actions"].astype(np.int64),
            success=bool(f["success"]),
        )
