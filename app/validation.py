"""What every request body shares: strict models, and bounds read from sim.spec.LIMITS so
they live once; and the base of the records the service stored as JSON and answers as stored."""

from __future__ import annotations

from typing import Any, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
)

from sim.spec import LIMITS

T = TypeVar("T")


def _bounded(name: str, default: Any = None) -> Any:
    low, high = LIMITS[name]
    return Field(default, ge=low, le=high, allow_inf_nan=False)


class Strict(BaseModel):
    # strict: a JSON false is not a seed, 0 is not a bool, 3.5 is not an integer
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class Recorded(BaseModel):
    """A record stored as JSON (a run's evaluation, a job's result), answered as it was stored:
    its fields are typed for the schema and for generated clients, a key the model does not
    name is kept, and none is added (a field the record lacks stays absent, not null), so
    records of every age answer as they always did."""

    model_config = ConfigDict(extra="allow")

    # No return annotation: with one, pydantic would give the schema that type's (an empty
    # one for Any) instead of the model's fields.
    @model_serializer(mode="wrap")
    def _as_stored(self, handler: SerializerFunctionWrapHandler):
        data = handler(self)
        kept = self.model_fields_set | set(self.model_extra or {})
        return {k: v for k, v in data.items() if k in kept}
