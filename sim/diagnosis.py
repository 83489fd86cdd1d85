"""Why episodes fail: each failed episode of a recording, read the way a failure is diagnosed
(per-agent matched distances, slots, anchors and actions over time), put in one of three kinds.

- `near_miss`: at the end the farthest agent is within `NEAR` of its slot;
- `stuck`: farther, and it kept choosing moves that did not move it (a wall or a body);
- `lost`: farther, and it stood still or wandered.

Used by `python -m bench.diagnose` on a trained policy; the decisions it informed are in
docs/lab/learners.md ("Why CRL-CBAM fails on containment-8").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.assignment import match, slots
from sim.evaluation import Recording
from sim.spec import ScenarioSpec
from sim.state import ACTION_VECTORS, State
from sim.world import agent_contacts, move

NEAR = 0.3  # metres: a farthest agent closer than this to its slot is a near miss
WINDOW = 20  # the last steps in which the farthest agent's behaviour is read


@dataclass
class Failure:
    episode: int  # index in the recordings
    kind: str  # near_miss | stuck | lost
    inside_at_end: (
        int  # agents within the success threshold (0.1 m) of their slots at the last step
    )
    most_inside: int  # the most agents ever inside at one step
    worst_agent: int
    worst_distance: float  # its matched distance at the last step, metres
    worst_still: float  # fraction of the last WINDOW steps it chose "stay"
    worst_blocked: float  # fraction of them it chose a move and did not move
    worst_net_move: float  # metres between its positions WINDOW steps apart
    one_move_succeeds: bool  # one move of the farthest agent alone would have ended the episode
    anchor_moves: int  # steps of the last WINDOW at which a ring's anchor angle changed

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _distances(
    spec: ScenarioSpec, pos: np.ndarray, landmarks: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(T, n) matched distances and (T, n, 2) slots of positions (T, n, 2) around fixed landmarks."""
    s = slots(
        spec, pos, np.ascontiguousarray(np.broadcast_to(landmarks, (len(pos),) + landmarks.shape))
    )
    return match(pos, s)[0], s


def _one_move_succeeds(spec: ScenarioSpec, rec: Recording, agent: int) -> bool:
    """Whether some move of `agent` alone, the others standing, ends the episode in success:
    the four moves as one batch through the world's own dynamics (walls clip, bodies push back,
    contacts count)."""
    moves = len(ACTION_VECTORS) - 1
    state = State(
        pos=np.repeat(rec.pos[-1][None], moves, axis=0),
        landmarks=np.repeat(rec.landmarks[None], moves, axis=0),
        obstacles=np.repeat(rec.obstacles[None], moves, axis=0),
        t=np.zeros(moves, dtype=np.int32),
        last_action=np.zeros((moves, spec.n_agents), dtype=np.int8),
    )
    actions = np.zeros((moves, spec.n_agents), dtype=np.int64)
    actions[:, agent] = np.arange(1, moves + 1)
    pos, touched = move(spec, state, actions)
    d = match(pos, slots(spec, pos, state.landmarks))[0]
    ok = (d < spec.success_threshold).all(axis=1) & ~(touched | agent_contacts(spec, pos)).any(
        axis=1
    )
    return bool(ok.any())


def diagnose(spec: ScenarioSpec, recordings: list[Recording]) -> list[Failure]:
    """One Failure per failed episode of `recordings` (from `sim.evaluation.evaluate(record=k)`)."""
    failures = []
    for e, rec in enumerate(recordings):
        if rec.success or len(rec.actions) == 0:
            continue
        d, s = _distances(spec, rec.pos, rec.landmarks)
        inside = (d < spec.success_threshold).sum(axis=1)
        worst = int(d[-1].argmax())
        acts = rec.actions[-WINDOW:, worst]
        moved = np.linalg.norm(np.diff(rec.pos[-WINDOW - 1 :, worst], axis=0), axis=1) > 1e-9
        still = float((acts == 0).mean())
        blocked = float(((acts != 0) & ~moved[-len(acts) :]).mean())
        net = float(
            np.linalg.norm(rec.pos[-1, worst] - rec.pos[-min(WINDOW, len(rec.pos) - 1) - 1, worst])
        )
        # The anchor of each ring is the angle of its first slot around its landmark.
        k = spec.k
        first = s[:, ::k] - rec.landmarks[None]
        angle = np.arctan2(first[..., 1], first[..., 0])
        turned = np.abs(np.angle(np.exp(1j * np.diff(angle[-WINDOW - 1 :], axis=0)))) > 1e-6
        one_move = _one_move_succeeds(spec, rec, worst)
        far = float(d[-1, worst])
        kind = "near_miss" if far < NEAR else ("stuck" if blocked >= 0.5 else "lost")
        failures.append(
            Failure(
                e,
                kind,
                int(inside[-1]),
                int(inside.max()),
                worst,
                round(far, 3),
                round(still, 2),
                round(blocked, 2),
                round(net, 3),
                one_move,
                int(turned.any(axis=1).sum()),
            )
        )
    return failures


def summary(failures: list[Failure], episodes: int) -> dict[str, Any]:
    kinds = {k: sum(f.kind == k for f in failures) for k in ("near_miss", "stuck", "lost")}
    return {
        "episodes": episodes,
        "failed": len(failures),
        **kinds,
        "one_move_from_success": sum(f.one_move_succeeds for f in failures),
        "anchor_still_at_end": sum(f.anchor_moves == 0 for f in failures),
    }
