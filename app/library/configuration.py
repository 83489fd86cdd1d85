"""A configuration: the (a, lambda) of the paper's memory module with the budget it was given and
whether it started from another run's policy. The library judges each configuration on its own
evidence (`key`), and every row that records one (a job, a case's results and its choice, a
policy, a cycle's candidate) is written from it (`columns`) instead of field by field.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from app.models import Case

if TYPE_CHECKING:
    from app.library.schemas import TargetIn, WarmStartPolicy


class Configured(Protocol):
    """What records an algorithm and its hyperparameters: a row, a selection, a proposal."""

    @property
    def algorithm(self) -> str: ...

    @property
    def hyperparameters(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class Configuration:
    algorithm: str
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    budget_env_steps: int = 0
    # Fine-tuned from another run's policy (a warm start) rather than trained from random weights.
    warm: bool = False

    @classmethod
    def of(cls, row: Configured, budget_env_steps: int = 0, warm: bool = False) -> Configuration:
        return cls(row.algorithm, row.hyperparameters, budget_env_steps, warm)

    def columns(self) -> dict[str, Any]:
        """The algorithm and hyperparameters as a row's columns."""
        return {"algorithm": self.algorithm, "hyperparameters": self.hyperparameters}

    def onto(self, case: Case) -> None:
        """Make this configuration the case's choice."""
        case.algorithm, case.hyperparameters = self.algorithm, self.hyperparameters

    def key(self) -> str:
        """The configuration's identity. Fine-tuned and trained from random weights are two
        configurations, so that each is judged on its own evidence."""
        return json.dumps(
            [
                self.algorithm,
                self.hyperparameters,
                self.budget_env_steps,
                *(["warm"] if self.warm else []),
            ],
            sort_keys=True,
        )


def is_warm(provenance: dict[str, Any] | None) -> bool:
    """Whether a result (its provenance) came from runs that started from a policy."""
    return bool((provenance or {}).get("warm_start"))


@dataclass(frozen=True)
class Ask:
    """What a user asks of the choice, as cognitive control takes it (a job's or a
    recommendation's request becomes one at the edge). "auto" and None leave a part to the
    library: the algorithm, its hyperparameters, the warm start, the stop rule and the cap."""

    algorithm: str = "auto"
    hyperparameters: dict[str, Any] | None = None
    # "auto", "never", or the policy to fine-tune.
    warm_start: str | WarmStartPolicy = "auto"
    # The stop rule asked for; "none": train to the cap; None: the default of an auto job.
    target: TargetIn | str | None = None
    # The most env steps per restart; None: the library proposes them.
    cap_env_steps: int | None = None
