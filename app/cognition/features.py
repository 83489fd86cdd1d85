"""Cognitive feature extraction f(e, x): a pure function of the spec, versioned.

Bump FEATURE_VERSION whenever a feature is added or its meaning changes; cases keep the version
they were extracted with and are re-extracted from their stored spec when it changes.
"""

from __future__ import annotations

import math

from sim.spec import ScenarioSpec

FEATURE_VERSION = 1

# name -> what it measures. Order is the vector order.
FEATURES: dict[str, str] = {
    "containment": "1 for group containment, 0 for formation control",
    "n_agents": "team size n",
    "n_landmarks": "landmarks m",
    "k": "agents per landmark, n / m",
    "map_size": "map side L, metres",
    "obstacle_density": "share of the map covered by obstacles",
    "agent_density": "share of the map covered by agents",
    "detection_rel": "detection radius / map side",
    "communication_rel": "communication radius / map side",
    "ring_rel": "ring radius R_k / map side",
    "episode_cap": "episode cap in steps",
    "move_rel": "one move (speed x dt) / ring radius",
}


def extract(spec: ScenarioSpec) -> dict[str, float]:
    area = spec.map_size**2
    return {
        "containment": 1.0 if spec.kind == "containment" else 0.0,
        "n_agents": float(spec.n_agents),
        "n_landmarks": float(spec.n_landmarks),
        "k": float(spec.k),
        "map_size": float(spec.map_size),
        "obstacle_density": spec.n_obstacles * math.pi * spec.obstacle_radius**2 / area,
        "agent_density": spec.n_agents * math.pi * spec.agent_radius**2 / area,
        "detection_rel": spec.detection_radius / spec.map_size,
        "communication_rel": spec.communication_radius / spec.map_size,
        "ring_rel": spec.ring_radius / spec.map_size,
        "episode_cap": float(spec.max_steps),
        "move_rel": spec.speed * spec.dt / spec.ring_radius,
    }


def vector(features: dict[str, float]) -> list[float]:
    return [float(features[name]) for name in FEATURES]
