"""The case library's bodies: a configuration's parts as a request names them (algorithm,
hyperparameters, budget, target, warm start), the selection cognitive control makes, and the
cases, results and algorithms the library answers."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, ClassVar, Literal, Protocol

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    WithJsonSchema,
)

from app.library.configuration import Ask
from app.scenarios.schemas import ScenarioIn, SpecOut
from app.settings import RunDevice, get_settings
from app.validation import Strict
from learn import registry


class BudgetIn(Strict):
    # The cap is a setting, checked in app.jobs.service.create_job (whose message names it); the schema
    # states the value in force so that clients and schemathesis know it too.
    env_steps: int = Field(
        ge=100,
        description="environment steps per restart (agent-steps = env_steps x n_agents); capped by COGRL_MAX_ENV_STEPS",
        json_schema_extra={"maximum": get_settings().max_env_steps},
    )


class TargetIn(Strict):
    """The stop rule of a job's runs (docs/cognition.md, "The stop rule")."""

    success_rate: float = Field(
        gt=0,
        le=100,
        description="validation success (percent, as every success_rate) at which a restart stops, "
        "once confirmed on fresh validation episodes",
    )
    confirm_episodes: int = Field(
        30, ge=30, le=1000, description="fresh validation episodes that confirm the target"
    )
    patience: int = Field(
        4,
        ge=1,
        le=50,
        description="curve points without a gain in the best success before a plateau may stop the run",
    )


class TargetOut(TargetIn):
    source: Literal["user", "default"] = "user"


class BudgetProposal(BaseModel):
    """The env steps a job's runs are given, and why (app/library/budgets.py)."""

    env_steps: int = Field(
        description="the schedules' budget: epsilon, learning-rate decay, curve cadence"
    )
    cap: int = Field(
        description="the most env steps a restart may train (the stop rule may end it sooner)"
    )
    source: Literal["user", "case", "size"]
    expected_env_steps: int = Field(description="env steps the records say the target takes")
    margin: float
    capped_by: str | None = None
    records: list[dict[str, Any]] = []
    why: str


def _target_kind(value: Any) -> str:
    # As warm_start: an error names what is wrong with the shape given, not with both.
    return "rule" if isinstance(value, dict | TargetIn) else "off"


TargetField = Annotated[
    Annotated[
        Annotated[TargetIn, Tag("rule")] | Annotated[Literal["none"], Tag("off")],
        Discriminator(_target_kind),
    ]
    | None,
    Field(
        description="when a restart may stop: a success rate to reach (confirmed on fresh "
        "validation episodes) or 'none' to train to the cap; unset: 95 % for 'auto' jobs, none "
        "for a named algorithm"
    ),
]


# The runtime checks (learn.registry.parse, app.library.control) name the field at fault; these
# schemas tell clients up front what the registry accepts.
AlgorithmName = Annotated[
    str,
    Field(max_length=32),
    WithJsonSchema(
        {
            "type": "string",
            "enum": ["auto", *registry.ALGORITHMS],
            "description": "'auto' lets cognitive control choose",
        }
    ),
]
HyperparameterOverrides = Annotated[
    dict[str, Any] | None,
    WithJsonSchema(
        {
            "anyOf": [
                *(e.params.model_json_schema() for e in registry.ALGORITHMS.values()),
                {"type": "null"},
            ],
            "description": "overrides; any given are kept as the user's choice",
        }
    ),
]


class WarmStartPolicy(Strict):
    """Start from this policy's weights (a policy id from a job's result or `GET /v1/policies`)."""

    policy: str = Field(min_length=1, max_length=32, description="the policy to fine-tune")


def _warm_start_kind(value: Any) -> str:
    # A tag per shape, so an error names what is wrong with the shape given, not with both.
    return "policy" if isinstance(value, dict | WarmStartPolicy) else "mode"


WarmStartIn = Annotated[
    Annotated[Literal["auto", "never"], Tag("mode")] | Annotated[WarmStartPolicy, Tag("policy")],
    Discriminator(_warm_start_kind),
    Field(
        description="policy transfer: 'auto' lets cognitive control start from the best policy of "
        "the nearest compatible case, 'never' trains from random weights, "
        '{"policy": id} fine-tunes that policy (same algorithm and network shape)'
    ),
]


class Asking(Protocol):
    """The fields of a request that ask of the choice: a job's and a recommendation's."""

    @property
    def algorithm(self) -> str: ...
    @property
    def hyperparameters(self) -> dict[str, Any] | None: ...
    @property
    def warm_start(self) -> str | WarmStartPolicy: ...
    @property
    def target(self) -> TargetIn | str | None: ...
    @property
    def budget(self) -> BudgetIn | None: ...


def ask_of(body: Asking) -> Ask:
    """What a request asks of cognitive control, as the service takes it."""
    return Ask(
        algorithm=body.algorithm,
        hyperparameters=body.hyperparameters,
        warm_start=body.warm_start,
        target=body.target,
        cap_env_steps=body.budget.env_steps if body.budget is not None else None,
    )


class RecommendationIn(ScenarioIn):
    """A scenario and an optional algorithm; or the whole body of `POST /v1/jobs`, whose fields
    that do not bear on the choice (budget, restarts, seed, eval_episodes, device) are accepted,
    checked as a job's would be, and listed in the answer's `ignored`."""

    algorithm: AlgorithmName = "auto"
    hyperparameters: HyperparameterOverrides = None
    warm_start: WarmStartIn = "auto"
    budget: BudgetIn | None = Field(
        None, description="a cap, as in a job body: the proposed budget never exceeds it"
    )
    target: TargetField = None
    restarts: int | None = Field(
        None, ge=1, description="accepted as in a job body; does not bear on the choice"
    )
    seed: int | None = Field(
        None,
        ge=0,
        le=2**31 - 1,
        description="accepted as in a job body; does not bear on the choice",
    )
    eval_episodes: int | None = Field(
        None, ge=1, le=1000, description="accepted as in a job body; does not bear on the choice"
    )
    device: RunDevice | None = Field(
        None, description="accepted as in a job body; does not bear on the choice"
    )

    IGNORED: ClassVar[tuple[str, ...]] = ("restarts", "seed", "eval_episodes", "device")

    def ignored(self) -> list[str]:
        """The job-body fields given that the recommendation does not use."""
        return [f for f in self.IGNORED if f in self.model_fields_set]


class Neighbour(BaseModel):
    case_id: str
    distance: float
    algorithm: str
    hyperparameters: dict[str, Any] = {}
    score: float
    score_lower: float | None = None
    restarts: int | None = None
    success_rate: float | None = None
    features: dict[str, float] = {}


class PortfolioEntry(BaseModel):
    """One (a, lambda) worth trying, best first; the job runs the first, cycles try the rest."""

    algorithm: str
    hyperparameters: dict[str, Any]
    source: Literal["case", "default"]
    case_id: str | None = None
    why: str


class WarmStart(BaseModel):
    """The policy a job's runs start from, and why (a warm start from another case)."""

    policy_id: str
    source: Literal["user", "case", "self_learning"]
    case_id: str | None = None  # the case whose best policy it is, when it is one
    job_id: str  # the job that trained it
    spec_id: str
    algorithm: str
    why: str


class Selection(BaseModel):
    algorithm: str
    hyperparameters: dict[str, Any]
    source: Literal["case", "default", "user", "self_learning"]
    reason: str
    confidence: float
    feature_version: int
    features: dict[str, float]
    neighbours: list[Neighbour] = []
    weights: dict[
        str, float
    ] = {}  # the features that weighed most in the distance to the chosen case
    user_overrides: list[str] = []
    portfolio: list[PortfolioEntry] = []
    match_radius: float | None = None
    warm_start_radius: float | None = None  # how far a case may be to lend its policy
    library_size: int | None = None  # active cases the matcher searched
    proposal: dict[str, Any] | None = None  # a self-learning candidate: cycle, case, source, why
    warm_start: WarmStart | None = None
    # What was asked of the warm start (auto, never, user) and, without a warm start, why not.
    warm_start_mode: Literal["auto", "never", "user"] = "auto"
    warm_start_note: str | None = None
    # The stop rule and the budget (app/library/budgets.py), and the reasons of every part of
    # the choice in one place: algorithm, hyperparameters, warm start, target, budget.
    target: TargetOut | None = None
    budget: BudgetProposal | None = None
    why: dict[str, str] = {}


class Recommendation(Selection):
    ignored: list[str] = Field(
        [],
        description="fields of the body (a job's) that do not bear on the choice and were ignored",
    )


class CaseOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    spec: SpecOut
    feature_version: int
    features: dict[str, float]
    algorithm: str
    hyperparameters: dict[str, Any]
    score: float
    score_std: float
    score_lower: float
    best_result_id: str | None = None
    metrics: dict[str, Any]
    restarts: int
    origin: str
    status: str
    created_at: datetime
    updated_at: datetime
    improved_at: datetime
    revisited_at: datetime | None = None


class QuarantineIn(Strict):
    # PostgreSQL's text cannot hold a NUL character: refused here (422), not at the INSERT (500).
    reason: str = Field(
        min_length=1,
        max_length=2000,
        pattern=r"^[^\x00]*$",
        description="why, kept in the case's audit trail (any text but the NUL character)",
    )


class CaseResultOut(BaseModel):
    """One result that competed for a case, with its outcome, the reason and its provenance."""

    model_config = ConfigDict(from_attributes=True)

    id: str
    job_id: str | None
    algorithm: str
    hyperparameters: dict[str, Any]
    score: float
    score_std: float
    restarts: int
    budget_env_steps: int
    metrics: dict[str, Any]
    outcome: str
    reason: str
    provenance: dict[str, Any]
    created_at: datetime


class CaseEventOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    action: str
    actor: str
    reason: str
    created_at: datetime


class AlgorithmOut(BaseModel):
    name: str
    title: str
    version: int
    description: str
    transfers_across_n: bool
    defaults: dict[str, Any]
    space: list[dict[str, Any]]


class ImportanceOut(BaseModel):
    """How much each hyperparameter sets the library's best results apart (within cases)."""

    algorithm: str
    results: int
    cases: int
    importances: dict[str, float] | None
    why: str
