"""Request and response bodies. Numeric bounds come from sim.spec.LIMITS, so they live once."""

from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Generic, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    WithJsonSchema,
    model_validator,
)

from app.settings import get_settings
from learn import registry
from sim.spec import LIMITS, PRESETS

if TYPE_CHECKING:
    from app.models import Job, Run
    from app.queries import Listing

T = TypeVar("T")


def _bounded(name: str, default: Any = None) -> Any:
    low, high = LIMITS[name]
    return Field(default, ge=low, le=high, allow_inf_nan=False)


class Strict(BaseModel):
    # strict: a JSON false is not a seed, 0 is not a bool, 3.5 is not an integer
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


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


class BudgetIn(Strict):
    # The cap is a setting, checked in app.jobs.create_job (whose message names it); the schema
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
    """The env steps a job's runs are given, and why (app/cognition/budgets.py)."""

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


# The runtime checks (learn.registry.parse, app.cognition.control) name the field at fault; these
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


# A preset's name as a Literal, so a bad one is refused with the names allowed. The names are known
# only at run time, which a type checker cannot follow: to mypy a preset's name is a string.
if TYPE_CHECKING:
    PresetName = str
else:
    PresetName = Literal[tuple(PRESETS)]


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

    def spec_fields(self) -> dict[str, Any]:
        """The ScenarioSpec arguments: preset first, then the given fields."""
        fields: dict[str, Any] = dict(PRESETS[self.preset]) if self.preset else {}
        for part in (self.task, self.environment):
            if part is not None:
                fields.update({k: v for k, v in part.model_dump().items() if v is not None})
        return fields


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


class JobIn(ScenarioIn):
    algorithm: AlgorithmName = "auto"
    hyperparameters: HyperparameterOverrides = None
    warm_start: WarmStartIn = "auto"
    budget: BudgetIn | None = Field(
        None,
        description="the most env steps per restart; unset: cognitive control proposes one "
        "from the library (selection.budget)",
    )
    target: TargetField = None
    restarts: int = Field(
        1,
        ge=1,
        description="independent restarts with their own seeds; capped by COGRL_MAX_RESTARTS",
        json_schema_extra={"maximum": get_settings().max_restarts},
    )
    seed: int = Field(
        0, ge=0, le=2**31 - 1, description="base seed; restart r trains with a seed derived from it"
    )
    eval_episodes: int | None = Field(
        None, ge=1, le=1000, description="validation episodes per restart (default 30)"
    )


class RecommendationIn(ScenarioIn):
    """A scenario and an optional algorithm; or the whole body of `POST /v1/jobs`, whose fields
    that do not bear on the choice (budget, restarts, seed, eval_episodes) are accepted, checked
    as a job's would be, and listed in the answer's `ignored`."""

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

    IGNORED: ClassVar[tuple[str, ...]] = ("restarts", "seed", "eval_episodes")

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
    """The policy a job's runs start from, and why (policy transfer between cases)."""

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
    # What was asked of policy transfer (auto, never, user) and, without a warm start, why not.
    warm_start_mode: Literal["auto", "never", "user"] = "auto"
    warm_start_note: str | None = None
    # The stop rule and the budget (app/cognition/budgets.py), and the reasons of every part of
    # the choice in one place: algorithm, hyperparameters, warm start, target, budget.
    target: TargetOut | None = None
    budget: BudgetProposal | None = None
    why: dict[str, str] = {}


class Recommendation(Selection):
    ignored: list[str] = Field(
        [],
        description="fields of the body (a job's) that do not bear on the choice and were ignored",
    )


class SpecOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: str
    hash: str
    kind: str
    body: dict[str, Any]


class RunOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    restart: int
    seed: int
    status: str
    env_steps: int
    updates: int
    attempts: int
    latest_evaluation: dict[str, Any] | None = None
    metrics: dict[str, Any] | None = None
    error: str | None = None
    stop: dict[str, Any] | None = Field(
        None,
        description="why the run stopped training (target_met, plateau, budget_spent, recalled) and when",
    )
    eta_s: float | None = Field(None, description="estimated seconds of training left")

    @classmethod
    def of(cls, run: Run, eta_s: float | None = None) -> RunOut:
        progress = run.progress or {}
        stop = progress.get("stop")
        if stop:
            # The confirmation that stopped it (fresh validation episodes), not the curve's 10.
            met = [c for c in stop.get("checks", []) if c.get("met") and "success_rate" in c]
            stop = {k: v for k, v in stop.items() if k != "checks"}
            if met:
                stop["confirmed_success_rate"] = met[-1]["success_rate"]
                stop["confirm_episodes"] = met[-1].get("episodes")
        return cls.model_validate(run).model_copy(
            update={
                "latest_evaluation": progress.get("evaluation"),
                "stop": stop or None,
                "eta_s": eta_s,
            }
        )


class ProgressOut(BaseModel):
    env_steps: int
    total_env_steps: int
    fraction: float
    latest_evaluation: dict[str, Any] | None = None
    target_success_rate: float | None = Field(
        None, description="the stop rule's target (percent); null: the runs train to the cap"
    )
    best_success_rate: float | None = Field(
        None,
        description="the best learning-curve point of any restart so far (percent, 10 validation "
        "episodes); the success that stopped a restart is its stop.confirmed_success_rate",
    )
    eta_s: float | None = Field(
        None,
        description="estimated seconds of training left at the measured speed, one restart after "
        "another: each to its schedules' budget, or its cap once past it; null until a restart has "
        "reported its speed",
    )
    runs: list[RunOut]


class JobOut(BaseModel):
    id: str
    status: str
    purpose: str
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    spec: SpecOut
    algorithm: str
    hyperparameters: dict[str, Any]
    selection: dict[str, Any]
    budget: dict[str, int]
    target: dict[str, Any] | None = None
    restarts: int
    seed: int
    progress: ProgressOut
    result: dict[str, Any] | None
    error: str | None
    cancel_requested: bool

    @classmethod
    def of(cls, job: Job) -> JobOut:
        """The API's view of a job, with live progress summed over its runs."""
        from app.models import TERMINAL

        runs = sorted(job.runs, key=lambda r: r.restart)
        done = sum(min(r.env_steps, job.budget_env_steps) for r in runs)
        total = job.budget_env_steps * job.restarts
        # A restart that stopped (its target met, a plateau, recalled) is complete, whatever share
        # of its cap it trained.
        share = sum(
            1.0 if r.status in TERMINAL else min(r.env_steps / job.budget_env_steps, 1.0)
            for r in runs
        )
        latest = None
        best = None
        for r in runs:
            point = (r.progress or {}).get("evaluation")
            if point and (
                latest is None or point.get("env_steps", 0) >= latest.get("env_steps", 0)
            ):
                latest = point
            for p in r.curve or ([point] if point else []):
                best = max(best or 0.0, p.get("success_rate", 0.0))
        etas = run_etas(job, runs)
        progress = ProgressOut(
            env_steps=done,
            total_env_steps=total,
            fraction=round(share / len(runs), 4) if runs and total else 0.0,
            latest_evaluation=latest,
            target_success_rate=(job.target or {}).get("success_rate"),
            best_success_rate=best,
            eta_s=round(sum(e for e in etas if e is not None), 1)
            if etas and all(e is not None for e in etas)
            else None,
            runs=[RunOut.of(r, e) for r, e in zip(runs, etas)],
        )
        columns = {
            f: getattr(job, f) for f in cls.model_fields if f not in ("spec", "budget", "progress")
        }
        return cls(
            **columns,
            spec=SpecOut.model_validate(job.spec),
            budget={
                "env_steps": job.budget_env_steps,
                "schedule_env_steps": job.schedule_env_steps or job.budget_env_steps,
            },
            progress=progress,
        )


def run_etas(job: Job, runs: list[Run]) -> list[float | None]:
    """Seconds of training left per run: 0 once over; else the env steps to its schedules' budget
    (or to the cap once past it) at the speed measured so far, by itself or, before it has
    reported, by the job's other runs; None while no run has reported a speed."""
    from app.models import TERMINAL

    schedule = job.schedule_env_steps or job.budget_env_steps
    speeds = [
        r.env_steps / wall
        for r in runs
        if r.env_steps and (wall := (r.progress or {}).get("wall_s"))
    ]
    fallback = sum(speeds) / len(speeds) if speeds else None
    out: list[float | None] = []
    for r in runs:
        if r.status in TERMINAL:
            out.append(0.0)
            continue
        wall = (r.progress or {}).get("wall_s")
        speed = r.env_steps / wall if r.env_steps and wall else fallback
        end = schedule if r.env_steps < schedule else job.budget_env_steps
        out.append(round(max(end - r.env_steps, 0) / speed, 1) if speed else None)
    return out


class Page(BaseModel, Generic[T]):
    """One page of a listing (app.queries.paginate)."""

    items: list[T]
    total: int = Field(
        description="rows over all pages, counted up to 10,000 (total_exact says if there are more)"
    )
    total_exact: bool = Field(True, description="false when more rows exist than `total`")
    limit: int
    offset: int
    next: str | None = Field(
        None, description="pass as `cursor` for the page after this one; null on the last page"
    )

    @classmethod
    def of(cls, listing: Listing[Any], items: list[T], limit: int, offset: int) -> Page[T]:
        """The answer for a page of app.queries (a Listing) whose rows became `items`."""
        return cls(
            items=items,
            total=listing.total,
            total_exact=listing.total_exact,
            limit=limit,
            offset=offset,
            next=listing.next,
        )


class Items(BaseModel, Generic[T]):
    """A listing short enough to answer whole."""

    items: list[T]


class CurvePoints(BaseModel):
    restart: int
    curve: list[dict[str, Any]]


class CurvesOut(BaseModel):
    job_id: str
    restarts: list[CurvePoints]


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


class PresetOut(BaseModel):
    """A preset's name and the ScenarioSpec fields it sets (which ones vary by preset)."""

    model_config = ConfigDict(extra="allow")

    name: str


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
