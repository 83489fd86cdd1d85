"""What every request body shares: strict models, and bounds read from sim.spec.LIMITS so
they live once."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
)

from sim.spec import LIMITS

if TYPE_CHECKING:
    pass


T = TypeVar("T")


def _bounded(name: str, default: Any = None) -> Any:
    low, high = LIMITS[name]
    return Field(default, ge=low, le=high, allow_inf_nan=False)


class Strict(BaseModel):
    # strict: a JSON false is not a seed, 0 is not a bool, 3.5 is not an integer
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
