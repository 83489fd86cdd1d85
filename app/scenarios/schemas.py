"""The scenario as the API takes it (a preset, or a task and an environment, with patches)
and answers it."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    model_validator,
)

from app.validation import Strict, _bounded
from sim.spec import PRESETS

if TYPE_CHECKING:
    pass


# A preset's name as a Literal, so a bad one is refused with the names allowed. The names are known
# only at run time, which a type checker cannot follow: to mypy a preset's name is a string.
if TYPE_CHECKING:
    PresetName = str
else:
    PresetName = Literal[tuple(PRESETS)]


class TaskIn(Strict):
    kind: Literal["formation", "containment"]
    n_agents: int = _bounded("n_agents")
    n_landmarks: int = _bounded("n_landmarks", 1)
    max_steps: int | None = _bounded("max_steps")
    success_threshold: float | None = _bounded("success_threshold")
    collision_penalty: float | None = _bounded("collision_penalty")
    distance_clip: float | None = _bounded("distance_clip")
    min_ring_radius: float | None = _bounded("min_ring_radius")


class EnvironmentIn(Strict):
    map_size: float | None = _bounded("map_size")
    n_obstacles: int | None = _bounded("n_obstacles")
    seed: int | None = _bounded("seed")
    agent_radius: float | None = _bounded("agent_radius")
    obstacle_radius: float | None = _bounded("obstacle_radius")
    detection_radius: float | None = _bounded("detection_radius")
    communication_radius: float | None = _bounded("communication_radius")
    mass: float | None = _bounded("mass")
    speed: float | None = _bounded("speed")
    dt: float | None = _bounded("dt")


class TaskPatch(TaskIn):
    """Overrides on top of a preset: every field optional."""

    kind: Literal["formation", "containment"] | None = None  # type: ignore[assignment]
    n_agents: int | None = _bounded("n_agents")  # type: ignore[assignment]
    n_landmarks: int | None = _bounded("n_landmarks")  # type: ignore[assignment]


class ScenarioIn(Strict):
    """A task and its environment, or a preset standing for both (fields given override it)."""

    # Stated in the schema as well as checked below: a preset, or a task with its kind and size.
    model_config = ConfigDict(
        json_schema_extra={
            "anyOf": [
                {"required": ["preset"], "properties": {"preset": {"type": "string"}}},
                {
                    "required": ["task"],
                    "properties": {
                        "task": {
                            "type": "object",
                            "required": ["kind", "n_agents"],
                            "properties": {
                                "kind": {"type": "string"},
                                "n_agents": {"type": "integer"},
                            },
                        }
                    },
                },
            ]
        }
    )

    preset: PresetName | None = None
    task: TaskPatch | None = None
    environment: EnvironmentIn | None = None

    @model_validator(mode="after")
    def _need_task(self) -> ScenarioIn:
        if self.preset is None:
            if self.task is None:
                raise ValueError("give either 'preset' or 'task'")
            missing = [f for f in ("kind", "n_agents") if getattr(self.task, f) is None]
            if missing:
                raise ValueError(f"task.{missing[0]} is required without a preset")
        return self


class SpecOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    hash: str
    kind: str
    body: dict[str, Any]


class PresetOut(BaseModel):
    """A preset's name and the ScenarioSpec fields it sets (which ones vary by preset)."""

    model_config = ConfigDict(extra="allow")

    name: str
