"""Cognitive feature extraction f(e, x): a pure function of the spec, versioned.

Bump FEATURE_VERSION whenever a feature is added or its meaning changes. A case keeps the version
its features were extracted with; the matcher re-extracts older ones from the case's stored spec
in memory, and the library rewrites them at the current version whenever it touches the case.
docs/cognition.md explains each feature and why it is there.
"""

from __future__ import annotations

import math

from sim.spec import ScenarioSpec

FEATURE_VERSION = 2

# name -> what it measures. Order is the vector order. Counts are log2 so that 5 -> 10 agents is
# as far as 10 -> 20 (a doubling is what changes a problem's difficulty, not a fixed increment).
FEATURES: dict[str, str] = {
    "containment": "1 for group containment (embodied landmarks), 0 for formation control",
    "log_agents": "log2 of the team size n",
    "log_landmarks": "log2 of the number of landmarks m",
    "log_k": "log2 of the agents per landmark, k = n / m",
    "log_map": "log2 of the map side L in metres",
    "obstacle_density": "share of the map covered by obstacles",
    "agent_density": "share of the map covered by the agents' bodies",
    "detection_rel": "detection radius / map side",
    "communication_rel": "communication radius / map side",
    "neighbours": "expected neighbours within the communication radius, (n - 1) pi r_c^2 / L^2, capped at n - 1",
    "ring_rel": "ring radius R_k / map side",
    "travel_rel": "half the map side in moves / episode cap: the share of an episode needed to cross to the centre",
    "precision_rel": "success threshold / one move (speed x dt): how fine the final placement must be",
    "collision_penalty": "penalty per agent-step in collision",
}


def extract(spec: ScenarioSpec) -> dict[str, float]:
    area = spec.map_size**2
    move = spec.speed * spec.dt
    n = spec.n_agents
    assert spec.n_obstacles is not None  # ScenarioSpec.__post_init__ resolves None
    return {
        "containment": 1.0 if spec.kind == "containment" else 0.0,
        "log_agents": math.log2(n),
        "log_landmarks": math.log2(spec.n_landmarks),
        "log_k": math.log2(spec.k),
        "log_map": math.log2(spec.map_size),
        "obstacle_density": spec.n_obstacles * math.pi * spec.obstacle_radius**2 / area,
        "agent_density": n * math.pi * spec.agent_radius**2 / area,
        "detection_rel": spec.detection_radius / spec.map_size,
        "communication_rel": spec.communication_radius / spec.map_size,
        "neighbours": min(float(n - 1), (n - 1) * math.pi * spec.communication_radius**2 / area),
        "ring_rel": spec.ring_radius / spec.map_size,
        "travel_rel": (spec.map_size / 2 / move) / spec.max_steps,
        "precision_rel": spec.success_threshold / move,
        "collision_penalty": float(spec.collision_penalty),
    }


def vector(features: dict[str, float]) -> list[float]:
    return [float(features[name]) for name in FEATURES]
