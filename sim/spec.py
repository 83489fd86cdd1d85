"""The scenario spec: every number of docs/scenarios.md as a validated parameter, within the
bounds of its "Limits".

A spec fixes one scenario (task + environment). Episodes of a scenario differ by their episode
seed; `seed` here is the *layout* seed that places the fixed obstacles.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

TaskKind = Literal["formation", "containment"]

# (low, high) of every numeric field; the API builds its request models from this table so the
# limits live in one place. Integers are inclusive bounds.
LIMITS: dict[str, tuple[float, float]] = {
    "n_agents": (1, 200),
    "n_landmarks": (1, 20),
    "map_size": (1.0, 20.0),
    "n_obstacles": (0, 20),
    "seed": (0, 2**31 - 1),
    "agent_radius": (0.01, 0.5),
    "obstacle_radius": (0.01, 1.0),
    "detection_radius": (0.1, 5.0),
    "communication_radius": (0.1, 5.0),
    "mass": (0.01, 100.0),
    "speed": (0.1, 5.0),
    "dt": (0.01, 1.0),
    "max_steps": (1, 1000),
    "success_threshold": (0.01, 1.0),
    "collision_penalty": (0.0, 10.0),
    "distance_clip": (0.1, 20.0),
    "min_ring_radius": (0.05, 5.0),
}

# Fraction of the map that the agents' bodies may cover; beyond it non-overlapping starts are
# rare enough that sampling stalls.
MAX_AGENT_COVER = 0.25


class SpecError(ValueError):
    """A spec that breaks a rule; `field` names the parameter at fault."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario. Defaults are those of docs/scenarios.md, "World (paper, section 5)"."""

    kind: TaskKind = "formation"
    n_agents: int = 5
    n_landmarks: int = 1
    map_size: float = 3.0
    # None: the task's default (2 fixed obstacles for formation, none for containment).
    n_obstacles: int | None = None
    seed: int = 0
    agent_radius: float = 0.1
    obstacle_radius: float = 0.2
    detection_radius: float = 0.8
    communication_radius: float = 1.0
    # Recorded, not used: the dynamics are first order, so mass never enters an update.
    mass: float = 1.0
    speed: float = 1.0
    dt: float = 0.1
    max_steps: int = 80
    success_threshold: float = 0.1
    collision_penalty: float = 0.5
    distance_clip: float = 2.0
    min_ring_radius: float = 0.5

    def __post_init__(self) -> None:
        if self.n_obstacles is None:
            object.__setattr__(self, "n_obstacles", 2 if self.kind == "formation" else 0)
        validate(self)

    @property
    def k(self) -> int:
        """Agents per landmark."""
        return self.n_agents // self.n_landmarks

    @property
    def ring_radius(self) -> float:
        """R_k = max(0.5, r_body + 2 r_agent, 3 k r_agent / (2 pi)) (docs/scenarios.md, "Slots and assignment")."""
        body = self.obstacle_radius if self.embodied_landmarks else 0.0
        return max(
            self.min_ring_radius,
            body + 2 * self.agent_radius,
            3 * self.k * self.agent_radius / (2 * math.pi),
        )

    @property
    def embodied_landmarks(self) -> bool:
        return self.kind == "containment"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def replace(self, **changes: Any) -> ScenarioSpec:
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScenarioSpec:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise SpecError(unknown[0], "unknown parameter")
        return cls(**data)


def other_team(spec: ScenarioSpec, n_agents: int, field: str) -> ScenarioSpec:
    """The scenario with a team of `n_agents` instead; SpecError naming `field` if it breaks a rule."""
    try:
        other = replace(spec, n_agents=n_agents)
        validate(other)
    except SpecError as exc:
        raise SpecError(field, f"a team of {n_agents} does not fit this scenario: {exc}") from exc
    return other


def validate(spec: ScenarioSpec) -> None:
    """Raise SpecError naming the field and the limit it breaks."""
    if spec.kind not in ("formation", "containment"):
        raise SpecError("kind", "must be 'formation' or 'containment'")
    for name, (low, high) in LIMITS.items():
        value = getattr(spec, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SpecError(name, "must be a number")
        if not math.isfinite(value):
            raise SpecError(name, "must be finite")
        if not low <= value <= high:
            raise SpecError(name, f"must be between {low:g} and {high:g}, got {value:g}")
    if spec.kind == "formation" and spec.n_landmarks != 1:
        raise SpecError("n_landmarks", "formation control has exactly 1 landmark")
    if spec.kind == "containment" and spec.n_landmarks < 2:
        raise SpecError("n_landmarks", "group containment needs at least 2 landmarks")
    if spec.n_agents % spec.n_landmarks:
        raise SpecError(
            "n_agents",
            f"n_agents / n_landmarks must be a whole number, got {spec.n_agents}/{spec.n_landmarks}",
        )
    cover = spec.n_agents * math.pi * spec.agent_radius**2 / spec.map_size**2
    if cover > MAX_AGENT_COVER:
        raise SpecError(
            "n_agents",
            f"agents would cover {cover:.0%} of the map; at most {MAX_AGENT_COVER:.0%} "
            f"(n_agents * pi * agent_radius^2 <= {MAX_AGENT_COVER} * map_size^2)",
        )
    half = spec.map_size / 2
    if spec.ring_radius + spec.agent_radius > half:
        raise SpecError(
            "map_size",
            f"the ring of radius {spec.ring_radius:.2f} m does not fit in a {spec.map_size:g} m map",
        )


_PRESET_TEAMS: dict[str, dict[str, Any]] = {
    "formation-5": dict(kind="formation", n_agents=5, n_landmarks=1, n_obstacles=2),
    "formation-10": dict(kind="formation", n_agents=10, n_landmarks=1, n_obstacles=2),
    "formation-15": dict(kind="formation", n_agents=15, n_landmarks=1, n_obstacles=2),
    "containment-8": dict(kind="containment", n_agents=8, n_landmarks=2, n_obstacles=0),
    "containment-10": dict(kind="containment", n_agents=10, n_landmarks=2, n_obstacles=0),
    "containment-14": dict(kind="containment", n_agents=14, n_landmarks=2, n_obstacles=0),
}

# Each team on the paper's 3 m map and on the 6 m map of the robustness experiment (5.3).
PRESETS: dict[str, dict[str, Any]] = {}
for _name, _team in _PRESET_TEAMS.items():
    PRESETS[_name] = dict(_team, map_size=3.0)
    PRESETS[f"{_name}-6m"] = dict(_team, map_size=6.0)


# The presets' landmarks per task: a short name says the landmarks only when they differ.
_PRESET_LANDMARKS = {"formation": 1, "containment": 2}


def short_name(body: Mapping[str, Any]) -> str:
    """A scenario's name in the presets' manner, from its fields (a spec's `to_dict()`, or a stored
    body): its task and team ("formation-5", "containment-8"), then its landmarks where they differ
    from the presets' ("containment-12-3lm") and its map where it is not 3 m ("formation-5-6m").
    Fields beyond these (obstacles, radii, seed) are not in it: scenarios may share a name."""
    kind, n = body.get("kind", "formation"), body.get("n_agents", 5)
    name = f"{kind}-{n}"
    landmarks = body.get("n_landmarks", _PRESET_LANDMARKS.get(kind))
    if landmarks != _PRESET_LANDMARKS.get(kind):
        name += f"-{landmarks}lm"
    map_size = body.get("map_size", 3.0)
    if map_size != 3.0:
        name += f"-{map_size:g}m"
    return name


def preset(name: str, **overrides: Any) -> ScenarioSpec:
    """The named preset, with any parameter overridden."""
    if name not in PRESETS:
        raise SpecError("preset", f"unknown preset {name!r}; one of {', '.join(PRESETS)}")
    return ScenarioSpec.from_dict({**PRESETS[name], **overrides})


# Stable, versioned names of the presets for code outside the service, in the id form of
# Gymnasium's and PettingZoo's registries (namespace/name-vN): sim.pettingzoo_env registers them
# with PettingZoo's, and sim.torchrl_env.make takes them. The version changes whenever what an
# agent sees or is paid under a name changes (a preset's numbers, the observation's layout
# (sim.observation.VERSION), the reward or the dynamics); a name of another version is then
# refused, never quietly given the new behaviour. A name without a version is the current one,
# as those registries resolve it.
ENV_NAMESPACE = "cogrl"
ENV_VERSION = 0
ENV_IDS: dict[str, str] = {f"{ENV_NAMESPACE}/{name}-v{ENV_VERSION}": name for name in PRESETS}
_ENV_ID = re.compile(r"^(?:(?P<namespace>[\w.-]+)/)?(?P<name>[\w:.-]+?)(?:-v(?P<version>\d+))?$")


def env_id(preset_name: str) -> str:
    """The registered name of a preset: `formation-5` -> `cogrl/formation-5-v0`."""
    if preset_name not in PRESETS:
        raise SpecError("preset", f"unknown preset {preset_name!r}; one of {', '.join(PRESETS)}")
    return f"{ENV_NAMESPACE}/{preset_name}-v{ENV_VERSION}"


def preset_of(name: str) -> str:
    """The preset a registered name stands for; SpecError naming what is wrong with another."""
    if name in ENV_IDS:
        return ENV_IDS[name]
    parsed = _ENV_ID.match(name)
    if parsed and parsed["name"] in PRESETS:
        current = env_id(parsed["name"])
        if parsed["namespace"] == ENV_NAMESPACE and parsed["version"] is None:
            return parsed["name"]
        if parsed["namespace"] == ENV_NAMESPACE:
            why = (
                f"version {parsed['version']} is not this cogrl's; it registers {current} "
                "(the version changes with what an agent sees or is paid)"
            )
            raise SpecError("env_id", f"{name!r}: {why}")
        if parsed["namespace"] is None:
            raise SpecError("env_id", f"{name!r}: a registered name has its namespace: {current}")
    raise SpecError("env_id", f"unknown name {name!r}; one of {', '.join(ENV_IDS)}")
