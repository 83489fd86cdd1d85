"""A job as the API takes it and answers it, with its runs, progress and curves."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
)

from app.jobs.service import Submission
from app.library.schemas import (
    AlgorithmName,
    BudgetIn,
    HyperparameterOverrides,
    TargetField,
    WarmStartIn,
    ask_of,
)
from app.models import TERMINAL, Job, Run
from app.scenarios import service as specs
from app.scenarios.schemas import ScenarioIn, SpecOut
from app.settings import RunDevice, get_settings
from app.validation import Recorded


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
    device: RunDevice | None = Field(
        None,
        description="where the restarts train: cpu (the job queue) or gpu (the gpu queue, "
        "served by `cogrl worker --queue gpu`; refused where COGRL_GPU_QUEUE is off); unset: "
        "COGRL_ROUTE_RUNS (cpu unless set)",
    )

    def submission(self) -> Submission:
        """The job as the service takes it: the scenario perceived (a broken rule is refused,
        naming its field), what is asked of the choice, and how the restarts run."""
        return Submission(
            spec=specs.build(self),
            ask=ask_of(self),
            restarts=self.restarts,
            seed=self.seed,
            eval_episodes=self.eval_episodes,
            device=self.device,
        )


class NeighbourRecord(Recorded):
    """A case cognitive control weighed: how far, its configuration and its evidence."""

    case_id: str | None = None
    distance: float | None = None
    algorithm: str | None = None
    hyperparameters: dict[str, Any] | None = None
    score: float | None = None
    score_lower: float | None = None
    restarts: int | None = None
    success_rate: float | None = None
    features: dict[str, float] | None = None


class PortfolioRecord(Recorded):
    algorithm: str | None = None
    hyperparameters: dict[str, Any] | None = None
    source: str | None = None
    case_id: str | None = None
    why: str | None = None


class WarmStartRecord(Recorded):
    policy_id: str | None = None
    source: str | None = None
    case_id: str | None = None
    job_id: str | None = None
    spec_id: str | None = None
    algorithm: str | None = None
    why: str | None = None


class TargetRecord(Recorded):
    success_rate: float | None = None
    confirm_episodes: int | None = None
    patience: int | None = None
    source: str | None = None


class BudgetRecord(Recorded):
    env_steps: int | None = Field(None, description="the schedules' budget")
    cap: int | None = Field(None, description="the most env steps a restart may train")
    source: str | None = Field(None, description="user, case or size")
    expected_env_steps: int | None = None
    margin: float | None = None
    capped_by: str | None = None
    records: list[dict[str, Any]] | None = None
    why: str | None = None


class SelectionRecord(Recorded):
    """The job's selection as cognitive control stored it (app.library.schemas.Selection), read
    leniently: a selection the service wrote otherwise (an imported case's job, an older
    version's) answers as stored instead of failing the job's answer."""

    algorithm: str | None = None
    hyperparameters: dict[str, Any] | None = None
    source: str | None = Field(None, description="case, default, user, self_learning, imported")
    reason: str | None = None
    confidence: float | None = None
    feature_version: int | None = None
    features: dict[str, float] | None = None
    neighbours: list[NeighbourRecord] | None = None
    weights: dict[str, float] | None = None
    user_overrides: list[str] | None = None
    portfolio: list[PortfolioRecord] | None = None
    match_radius: float | None = None
    warm_start_radius: float | None = None
    library_size: int | None = None
    proposal: dict[str, Any] | None = None
    warm_start: WarmStartRecord | None = None
    warm_start_mode: str | None = None
    warm_start_note: str | None = None
    target: TargetRecord | None = None
    budget: BudgetRecord | None = None
    why: dict[str, str] | None = None


class Evaluation(Recorded):
    """Validation episodes of a policy (sim.evaluation): a curve point, a restart's result."""

    success_rate: float | None = Field(None, description="percent of episodes solved")
    mean_reward: float | None = Field(None, description="reward per agent-step")
    mean_steps: float | None = Field(None, description="steps to success (the cap when not)")
    collisions: float | None = Field(None, description="collisions per episode")
    final_distance: float | None = Field(None, description="metres from the goal at the end")
    episodes: int | None = None
    env_steps: int | None = Field(None, description="env steps trained when evaluated")
    updates: int | None = None
    wall_s: float | None = None


class Stop(Recorded):
    """Why a run stopped training, and when (docs/cognition.md, "The stop rule")."""

    reason: str | None = Field(None, description="target_met, plateau, budget_spent, recalled, ...")
    env_steps: int | None = None
    target: float | None = None
    confirmed_success_rate: float | None = Field(
        None, description="the fresh validation episodes' success that confirmed the target"
    )
    confirm_episodes: int | None = None


class Spread(Recorded):
    """One metric over a job's restarts."""

    mean: float | None = None
    std: float | None = None
    min: float | None = None
    max: float | None = None


class RestartResult(Evaluation):
    restart: int | None = None
    seed: int | None = None
    policy_id: str | None = None
    stop: Stop | None = None


class CaseOutcome(Recorded):
    """How the result was filed into the case library (first, replaced, kept_incumbent, ...)."""

    id: str | None = None
    outcome: str | None = None
    reason: str | None = None


class Score(Recorded):
    """The library's score of the result: mean and spread over restarts, and its lower bound."""

    mean: float | None = None
    std: float | None = None
    lower: float | None = None
    restarts: int | None = None


class Result(Recorded):
    """A finished job's result: per restart, aggregated, scored, filed, and any recall."""

    restarts: list[RestartResult] | None = None
    failed_restarts: list[dict[str, Any]] | None = None
    aggregate: dict[str, Spread] | None = Field(
        None, description="each metric's mean, std, min and max over the restarts"
    )
    score: Score | None = None
    policy_id: str | None = Field(None, description="the best restart's policy")
    evaluation: dict[str, Any] | None = None
    case: CaseOutcome | None = None
    recall: dict[str, Any] | None = Field(
        None, description="the library's policy that met the target untrained, when it did"
    )


class RunOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    restart: int
    seed: int
    status: str
    env_steps: int
    updates: int
    attempts: int
    latest_evaluation: Evaluation | None = None
    metrics: Evaluation | None = None
    error: str | None = None
    stop: Stop | None = Field(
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
        columns = {f: getattr(run, f) for f in ("restart", "seed", "status", "env_steps")}
        columns |= {f: getattr(run, f) for f in ("updates", "attempts", "metrics", "error")}
        return cls.model_validate(
            {
                **columns,
                "latest_evaluation": progress.get("evaluation"),
                "stop": stop or None,
                "eta_s": eta_s,
            }
        )


class ProgressOut(BaseModel):
    env_steps: int
    total_env_steps: int
    fraction: float
    latest_evaluation: Evaluation | None = None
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
    selection: SelectionRecord
    budget: dict[str, int]
    target: dict[str, Any] | None = None
    restarts: int
    seed: int
    device: str = Field(description="where its restarts train: cpu or gpu (the gpu queue)")
    progress: ProgressOut
    result: Result | None
    error: str | None
    cancel_requested: bool

    @classmethod
    def of(cls, job: Job) -> JobOut:
        """The API's view of a job, with live progress summed over its runs."""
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


class CurvePoints(BaseModel):
    restart: int
    curve: list[dict[str, Any]]


class CurvesOut(BaseModel):
    job_id: str
    restarts: list[CurvePoints]


class MetricPoint(BaseModel):
    """One kept report of a run's training metrics."""

    env_steps: int
    updates: int
    wall_s: float = Field(description="training seconds so far, resumes included")
    values: dict[str, float | None] = Field(
        description="the learner's metrics at that report: loss (or its losses), epsilon, ..."
    )


class RestartMetrics(BaseModel):
    restart: int
    series: list[MetricPoint]


class MetricsOut(BaseModel):
    job_id: str
    every_s: float = Field(description="the most often a report is kept (COGRL_METRICS_EVERY_S)")
    restarts: list[RestartMetrics]
