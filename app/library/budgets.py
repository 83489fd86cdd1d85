"""The budget and target cognitive control proposes for a job (docs/cognition.md, "Budgets").

A job need not guess its budget. Its runs train towards a target success rate under the stop
rule (learn.common.StopRule), and the library says how long that took before:

- **From the nearest cases' records.** For the nearest cases of the same task and algorithm
  (within the warm-start radius), the runs of each incumbent result are read: the env steps at
  which a run's stop rule confirmed the target, else the first learning-curve point at or above
  it. A case counts when every restart reached the target; its steps are the slowest restart's,
  scaled by the size fit from the case's team to this one. Records of the same start (fine-tuned
  from a policy, or from random weights) as this job come first.
- **From the scenario's size**, when no neighbour has such a record: a line per task through the
  env steps CRL-CBAM's validation curve first reached 95 % on the presets at the registry defaults
  (docs/results.md, the slowest of seeds 0 to 2). A run that starts from a policy is proposed a
  quarter of it: bench-warm-start measured 16.7x to 28x fewer env steps to 80 % for fine-tuning.

The expected steps are the schedules' budget (epsilon and learning-rate decay, curve cadence);
the cap is MARGIN times that, never above COGRL_MAX_ENV_STEPS nor the user's budget, which is a
cap when given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.errors import InvalidField
from app.library.configuration import is_warm
from app.library.schemas import BudgetProposal, TargetIn, TargetOut
from app.models import Case, CaseResult, Run, RunStatus
from app.settings import get_settings
from learn import registry
from sim.spec import ScenarioSpec

# An `auto` job's target without one of its own (percent of validation episodes).
DEFAULT_TARGET = 95.0
# The cap over the expected steps. The expected steps are already the slowest of three seeds; the
# presets' slowest seed took 1.25x (containment-8) to 1.6x (formation-5) the fastest's steps to
# 95 %, so 1.5x on top leaves room for a seed slower than any measured.
MARGIN = 1.5
# A run that starts from a policy is proposed this share of the cold size fit (see above).
WARM_SHARE = 0.25
# No proposal below this: ten curve points of 200 env steps (8 vector steps of the default 8 envs
# and more), so the stop rule has points to read.
MIN_ENV_STEPS = 2000
ROUND_TO = 1000

# (env steps at n = 0, env steps per agent) of the cold size fit, per task: formation 32,000 at
# N = 5 and 100,000 at N = 15 (it reached 90 %, one seed 80 %, by then); containment 60,000 at
# N = 8 and 90,000 at N = 14.
SIZE_FIT: dict[str, tuple[float, float]] = {
    "formation": (-2000.0, 6800.0),
    "containment": (20000.0, 5000.0),
}


def _speed(algorithm: str) -> float:
    """Agent-steps per second of this algorithm's loop on the deployment's workers (the
    algorithm's `loop_speed`, scaled by COGRL_WORKER_SPEED); an unknown name gets the slowest."""
    known = registry.ALGORITHMS.get(algorithm)
    speed = known.loop_speed if known else min(a.loop_speed for a in registry.ALGORITHMS.values())
    return speed * get_settings().worker_speed


def wall_s(algorithm: str, n_agents: int, env_steps: int, eval_env_steps: int = 0) -> float:
    """Seconds one run of `env_steps` (and its final evaluation) is expected to take on a
    worker: agent-steps over the measured loop speed. Evaluation steps are counted at the same
    speed, which overstates them (no updates): the estimate errs long, as a limit should."""
    return (env_steps + eval_env_steps) * n_agents / _speed(algorithm)


def steps_within(algorithm: str, n_agents: int, seconds: float, eval_env_steps: int = 0) -> int:
    """The most env steps a run can train and still be evaluated within `seconds`."""
    return max(0, int(seconds * _speed(algorithm) / n_agents) - eval_env_steps)


def size_fit(kind: str, n_agents: int) -> float:
    """Env steps a cold CRL-CBAM run at the defaults is expected to need to 95 % on this task and
    team size (the line through the presets' measured budgets; at least MIN_ENV_STEPS)."""
    a, b = SIZE_FIT[kind]
    return max(float(MIN_ENV_STEPS), a + b * n_agents)


def _round_up(steps: float) -> int:
    return max(MIN_ENV_STEPS, int(math.ceil(steps / ROUND_TO)) * ROUND_TO)


def target_for(algorithm: str, asked: TargetIn | str | None) -> TargetOut | None:
    """The stop rule a job asked for, or the default one of an `auto` job; None: train to the
    cap (an explicit algorithm without a target, or `"target": "none"`)."""
    if asked == "none" or (asked is None and algorithm != "auto"):
        return None
    if asked is None:
        return TargetOut(success_rate=DEFAULT_TARGET, source="default")
    assert isinstance(asked, TargetIn)
    return TargetOut(**asked.model_dump(), source="user")


def steps_to_target(run: Run, target: float) -> int | None:
    """The env steps at which a finished run met `target` (percent): its stop rule's confirmed
    stop, else its first curve point at or above it; None when it never did."""
    stop = (run.progress or {}).get("stop") or {}
    if stop.get("reason") in ("target_met", "recalled") and (stop.get("target") or 0) >= target:
        return int(stop.get("env_steps", 0))
    for point in run.curve or []:
        if point.get("success_rate", 0.0) >= target:
            return int(point["env_steps"])
    return None


def case_records(
    session: Session, cases: Sequence[tuple[Case, float]], target: float
) -> list[dict[str, Any]]:
    """Each case's record of reaching `target` with its incumbent: the slowest restart's env
    steps, whether it started from a policy, and its distance (cases none of whose incumbent's
    restarts all reached the target are left out). One query for all of them."""
    by_result = {c.best_result_id: (c, d) for c, d in cases if c.best_result_id}
    if not by_result:
        return []
    rows = session.execute(
        select(CaseResult.id, CaseResult.provenance, Run)
        .join(Run, Run.job_id == CaseResult.job_id)
        .where(CaseResult.id.in_(list(by_result)), Run.status == RunStatus.SUCCEEDED)
    ).all()
    runs: dict[str, list[Run]] = {}
    warm: dict[str, bool] = {}
    for result_id, provenance, run in rows:
        runs.setdefault(result_id, []).append(run)
        warm[result_id] = is_warm(provenance)
    out = []
    for result_id, (case, distance) in by_result.items():
        steps = [steps_to_target(r, target) for r in runs.get(result_id, [])]
        if not steps or any(s is None for s in steps):
            continue
        out.append(
            {
                "case_id": case.id,
                "distance": round(distance, 4),
                "n_agents": case.spec.body["n_agents"],
                "warm": warm[result_id],
                "env_steps": max(s for s in steps if s is not None),
                "restarts": len(steps),
            }
        )
    return sorted(out, key=lambda r: r["distance"])


def propose(
    session: Session,
    spec: ScenarioSpec,
    algorithm: str,
    warm: bool,
    target: TargetOut | None,
    cases: Sequence[tuple[Case, float]],
    cap: int | None,
) -> BudgetProposal:
    """The budget of a job: the schedules' env steps and the cap, with the reasons.
    `cases`: the neighbours that may hold a record (same task, nearest first); `cap`: the user's
    budget, if any."""
    settings = get_settings()
    reasons: list[str] = []
    rate = target.success_rate if target is not None else DEFAULT_TARGET
    start = "fine-tuned from a policy" if warm else "from random weights"
    records = case_records(session, [(c, d) for c, d in cases if c.algorithm == algorithm], rate)
    same = [r for r in records if r["warm"] == warm]
    # A fine-tune needs no more than a cold run did: a cold record bounds a warm job, not the reverse.
    usable = same or ([r for r in records if not r["warm"]] if warm else [])
    if usable:
        r = usable[0]
        scale = size_fit(spec.kind, spec.n_agents) / size_fit(spec.kind, r["n_agents"])
        expected = r["env_steps"] * scale
        source = "case"
        reasons.append(
            f"case {r['case_id']} at distance {r['distance']:.3f} reached {rate:g} % in "
            f"{r['env_steps']:,} env steps (slowest of {r['restarts']} restart(s), "
            f"{'fine-tuned' if r['warm'] else 'from random weights'}), scaled by {scale:.2f} "
            f"from {r['n_agents']} to {spec.n_agents} agents"
        )
        if warm and not r["warm"]:
            reasons.append("no fine-tuned record nearby: the cold one bounds it")
    else:
        expected = size_fit(spec.kind, spec.n_agents) * (WARM_SHARE if warm else 1.0)
        source = "size"
        reasons.append(
            f"no neighbour of {algorithm} with a record of {rate:g} %: the size fit for "
            f"{spec.kind} at {spec.n_agents} agents"
            + (f", a quarter of it since the run is {start}" if warm else "")
        )
    env_steps = _round_up(expected)
    capped_by = None
    limit = settings.max_env_steps if cap is None else min(cap, settings.max_env_steps)
    # Without the user's budget, the cap is also what the time limit holds (with a user's budget
    # past it the submit is refused instead, app.jobs.quotas.check_wall_time).
    in_time = steps_within(
        algorithm,
        spec.n_agents,
        settings.job_time_limit_s,
        eval_env_steps=settings.eval_episodes * spec.max_steps,
    )
    timed = cap is None and in_time < limit
    if timed:
        limit = max(in_time // ROUND_TO * ROUND_TO, MIN_ENV_STEPS)
    proposed_cap = _round_up(expected * MARGIN) if target is not None else env_steps
    if cap is not None and target is None:
        env_steps = proposed_cap = cap  # no stop rule: the run takes the budget it was given
        reasons.append(f"no target: the run trains the user's {cap:,} env steps")
    elif cap is not None:
        proposed_cap = cap
        reasons.append(f"the user's budget of {cap:,} env steps is the cap")
    elif target is not None:
        reasons.append(f"cap: {MARGIN:g}x the expected steps")
    if proposed_cap > limit:
        capped_by = (
            "COGRL_JOB_TIME_LIMIT_S"
            if timed
            else ("COGRL_MAX_ENV_STEPS" if limit == settings.max_env_steps else "budget")
        )
        reasons.append(f"capped at {limit:,} env steps ({capped_by})")
        proposed_cap = limit
    env_steps = min(env_steps, proposed_cap)
    return BudgetProposal(
        env_steps=env_steps,
        cap=proposed_cap,
        source="user" if cap is not None and target is None else source,
        expected_env_steps=int(round(expected)),
        margin=MARGIN,
        capped_by=capped_by,
        records=records[:3],
        why="; ".join(reasons),
    )


def check_caps(
    env_steps: int | None,
    restarts: int | None,
    env_steps_loc: tuple[str, ...] = ("budget", "env_steps"),
) -> None:
    """The service's caps on env steps per restart and on restarts (settings, so not in the
    schema's bounds), for jobs, recommendations and self-learning cycles alike. `env_steps_loc`
    names the field the steps came in: a cycle's per-candidate steps are not a job's budget."""
    settings = get_settings()
    if env_steps is not None and env_steps > settings.max_env_steps:
        raise InvalidField(
            env_steps_loc, f"must be at most {settings.max_env_steps} (COGRL_MAX_ENV_STEPS)"
        )
    if restarts is not None and restarts > settings.max_restarts:
        raise InvalidField(
            ("restarts",), f"must be at most {settings.max_restarts} (COGRL_MAX_RESTARTS)"
        )
