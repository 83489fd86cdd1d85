"""Pruning a self-learning TPE candidate on its learning curve (docs/cognition.md, "Self-learning
under the stop rule").

At every learning-curve point of a run of a TPE candidate, its stop rule's judge
(learn.common.StopRule.judge) builds an in-memory Optuna study from the finished runs of the
other TPE candidates of the same case, this cycle's and earlier cycles': each run is a trial whose
intermediate values are its validation success (percent) by env steps, COMPLETE or PRUNED as it
ended. The run itself is added as a RUNNING trial with its curve so far, and Optuna's
SuccessiveHalvingPruner says whether it goes on.

Why successive halving and not Hyperband: a case has a handful of TPE runs (one or two candidates
per cycle, times the restarts), and Hyperband splits them into brackets that each see a fraction
of them, so most decisions would rest on one or two trials; with one bracket every decision sees
every run. Its rung steps are fixed (a fifth of the run's cap, then doubling), not estimated
from the trials ("auto"), because runs stop at different env steps under the stop rule.

Asynchronous successive halving keeps, on each trial, the value it had when it completed a rung
(Optuna writes it as a system attribute while the trial runs). A study rebuilt from the database
has none, so each finished run gets the values ASHA would have recorded for it: its success at
its first curve point at or past each rung's step (a pruned run reached no rung past the one it
was pruned at). The running trial gets those of its earlier points, so the pruner decides only
at the rung its newest point completes, as it would live. The judge reads the database once per
curve point and is deterministic in the database's rows and the curve (a resumed run replays).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from app.db import session_factory
from app.models import CycleCandidate, Job, Run, RunStatus

log = logging.getLogger("cogrl.pruning")

PRUNED = "pruned"  # the stop reason of a pruned run (learn.common's reasons are its peers)
# The first rung is at a fifth of the run's cap: two curve points (10 validation episodes each)
# of an RL curve say little before that.
FIRST_RUNG_SHARE = 5
# Half of the runs that complete a rung go on to the next (rungs at 1/5, 2/5 and 4/5 of the cap):
# gentler than Optuna's default of 4, since a curve point moves in steps of 10 %.
REDUCTION_FACTOR = 2
# No run is pruned until this many other TPE runs of its case have finished.
MIN_TRIALS = 3

Judge = Callable[[list[dict[str, float]]], str | None]
Opener = Callable[[], AbstractContextManager[Session]]


@dataclass(frozen=True)
class Finished:
    """A finished run of another TPE candidate of the case: its curve and how it ended."""

    values: dict[int, float]  # success (percent) by env steps
    pruned: bool
    value: float  # its final validation success (the trial's objective)


def intermediate(curve: list[dict[str, Any]]) -> dict[int, float]:
    """A learning curve as Optuna intermediate values: success rate by (integer) env steps."""
    return {int(p["env_steps"]): float(p["success_rate"]) for p in curve}


def first_rung(cap: int) -> int:
    return max(1, cap // FIRST_RUNG_SHARE)


def rung_values(
    values: dict[int, float], min_resource: int, pruned: bool = False
) -> dict[str, Any]:
    """The system attributes Optuna's asynchronous successive halving leaves on a trial with
    these intermediate values: at each rung it completed, the value of its first step at or past
    the rung's step. A pruned trial's last step completed one rung only (it was pruned there)."""
    from optuna.pruners._successive_halving import _completed_rung_key

    attrs: dict[str, Any] = {}
    rung = 0
    steps = sorted(values)
    for i, step in enumerate(steps):
        while step >= min_resource * REDUCTION_FACTOR**rung:
            attrs[_completed_rung_key(rung)] = values[step]
            rung += 1
            if pruned and i == len(steps) - 1:
                break
    return attrs


def finished_trials(session: Session, case_id: str, job_id: str) -> list[Finished]:
    """The finished runs of the case's other TPE candidate jobs, in the order they finished (one
    query). Runs that failed or were cancelled have no curve and are not evidence."""
    rows = session.execute(
        select(Run.curve, Run.progress, Run.metrics)
        .join(CycleCandidate, CycleCandidate.job_id == Run.job_id)
        .where(
            CycleCandidate.case_id == case_id,
            CycleCandidate.source == "tpe",
            Run.status == RunStatus.SUCCEEDED,
            Run.job_id != job_id,
        )
        .order_by(Run.finished_at, Run.id)
    ).all()
    out = []
    for curve, progress, metrics in rows:
        values = intermediate(curve or [])
        if not values:  # recalled at 0 env steps: no curve
            continue
        final = (metrics or {}).get("success_rate")
        out.append(
            Finished(
                values=values,
                pruned=((progress or {}).get("stop") or {}).get("reason") == PRUNED,
                value=float(final if final is not None else values[max(values)]),
            )
        )
    return out


def study_of(
    others: list[Finished], curve: list[dict[str, float]], cap: int
) -> tuple[Any, Any, Any]:
    """The in-memory study (direction maximize), its pruner, and the running trial of `curve`."""
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    r = first_rung(cap)
    pruner = optuna.pruners.SuccessiveHalvingPruner(
        min_resource=r, reduction_factor=REDUCTION_FACTOR, min_early_stopping_rate=0
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optuna's experimental-feature warnings
        study = optuna.create_study(direction="maximize", pruner=pruner, study_name="pruning")
    for t in others:
        study.add_trial(
            optuna.trial.create_trial(
                state=TrialState.PRUNED if t.pruned else TrialState.COMPLETE,
                value=None if t.pruned else t.value,
                intermediate_values=t.values,
                system_attrs=rung_values(t.values, r, pruned=t.pruned),
            )
        )
    mine = intermediate(curve)
    last = max(mine)
    study.add_trial(
        optuna.trial.create_trial(
            state=TrialState.RUNNING,
            intermediate_values=mine,
            system_attrs=rung_values({s: v for s, v in mine.items() if s != last}, r),
        )
    )
    [running] = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    return study, pruner, running


def should_prune(others: list[Finished], curve: list[dict[str, float]], cap: int) -> bool:
    """Whether successive halving prunes the run with this curve so far against the others."""
    if len(others) < MIN_TRIALS or not curve:
        return False
    study, pruner, trial = study_of(others, curve, cap)
    return bool(pruner.prune(study, trial))


def judge_for(job: Job, open_session: Opener | None = None) -> Judge | None:
    """The stop rule's judge of a job's runs: successive halving against the case's other TPE
    runs for a self-learning TPE candidate, None (no judge) for every other job. `open_session`:
    where the judge reads the database (a new session of the service's engine by default)."""
    proposal = (job.selection or {}).get("proposal") or {}
    case_id = proposal.get("case_id")
    if job.purpose != "self_learning" or proposal.get("source") != "tpe" or not case_id:
        return None
    job_id, cap = job.id, job.budget_env_steps
    opener: Opener = open_session or session_factory()

    def judge(curve: list[dict[str, float]]) -> str | None:
        try:
            with opener() as session:
                others = finished_trials(session, case_id, job_id)
        except SQLAlchemyError as exc:  # the run goes on unjudged at this point
            log.warning(
                "pruning of job %s skipped at %s env steps: %s",
                job_id,
                curve[-1]["env_steps"] if curve else 0,
                type(exc).__name__,
            )
            return None
        if not should_prune(others, curve, cap):
            return None
        log.info(
            "job %s pruned at %d env steps (success %.1f %%) against %d other TPE run(s) of case %s",
            job_id,
            int(curve[-1]["env_steps"]),
            curve[-1]["success_rate"],
            len(others),
            case_id,
        )
        return PRUNED

    return judge
