"""A self-learning cycle as the API takes it and answers it."""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Any

from pydantic import (
    BaseModel,
    Field,
)

from app.library.schemas import BudgetIn
from app.validation import Strict

if TYPE_CHECKING:
    pass


class CycleIn(Strict):
    """A self-learning cycle's plan; every field defaults to the COGRL_SELF_LEARNING_* settings."""

    budget: BudgetIn | None = Field(
        None,
        description="training compute of the whole cycle, env steps over every candidate restart",
    )
    candidate_env_steps: int | None = Field(
        None,
        ge=100,
        description="env steps per candidate restart; default: the budget the case's incumbent was trained with",
    )
    restarts: int | None = Field(
        None, ge=1, description="restarts per candidate; capped by COGRL_MAX_RESTARTS"
    )
    cases: int | None = Field(None, ge=1, le=100, description="cases to sample")
    candidates_per_case: int | None = Field(None, ge=1, le=20)
    case_ids: list[str] | None = Field(
        None, max_length=100, description="revisit these cases instead of sampling"
    )
    fixed_hyperparameters: dict[str, Any] | None = Field(
        None,
        description="applied to every candidate that has them (not to re-tests); TPE searches the rest",
    )
    eval_episodes: int | None = Field(None, ge=1, le=1000)
    tpe_top: int | None = Field(
        None,
        ge=1,
        le=30,
        description="TPE searches only this many hyperparameters, the most important by the "
        "library's history (GET /v1/algorithms/{name}/importance); the rest stay at the "
        "incumbent's values. Default: the whole space (also while importance is not yet known)",
    )


class CandidateOut(BaseModel):
    """One candidate a cycle tried: its proposal, its job and what became of it."""

    position: int
    case_id: str
    source: str
    why: str
    algorithm: str
    hyperparameters: dict[str, Any]
    job_id: str | None
    job_status: str | None
    outcome: str | None
    reason: str | None
    score: dict[str, Any] | None  # mean, std and restarts of the candidate's filed result


class CycleOut(BaseModel):
    id: str
    status: str
    trigger: str
    actor: str
    plan: dict[str, Any]
    budget: dict[str, int]
    spent_env_steps: int
    sampled: list[dict[str, Any]]
    tried: list[CandidateOut]
    kept: list[dict[str, Any]]
    summary: dict[str, Any]
    error: str | None
    created_at: datetime
    finished_at: datetime | None
