"""What the job page says of a job's target, budget, stops and time left (app/web/pages.py).

Everything here reads JobOut's dict (`JobOut.of(job).model_dump()`) with `.get`: jobs made before
the stop rule have no target, budget or `why` in their selection and no `stop` on their runs,
and their pages must render all the same.
"""

from __future__ import annotations

from typing import Any

# Why a restart stopped training, as a reader says it (learn.common's reasons; "pruned" is a
# self-learning pruner's).
STOP_LABELS: dict[str, str] = {
    "target_met": "target met",
    "plateau": "plateau",
    "budget_spent": "budget spent",
    "recalled": "recalled, not trained",
    "pruned": "pruned",
}
# The order and the names of the selection's reasons (app.library.control.with_budget).
WHY_LABELS: dict[str, str] = {
    "algorithm": "algorithm",
    "hyperparameters": "hyperparameters",
    "warm_start": "warm start",
    "target": "target",
    "budget": "budget",
}
BUDGET_SOURCES: dict[str, str] = {
    "user": "the user's budget",
    "case": "the nearest cases' records",
    "size": "the scenario's size",
}


def duration(seconds: float | None) -> str:
    """Seconds as a person reads a time left: "45 s", "3 min 20 s", "2 h 05 min"; "—" unknown."""
    if seconds is None:
        return "—"
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def percent(value: float | None) -> str:
    """A success rate in percent: whole numbers as such, else one decimal (99.5 is not 100)."""
    if value is None:
        return "—"
    return f"{round(value, 1):g} %"


def stop_reason(stop: dict[str, Any] | None) -> str:
    """'target met', or '' for a run that has not stopped."""
    if not stop or not stop.get("reason"):
        return ""
    reason = str(stop["reason"])
    return STOP_LABELS.get(reason, reason.replace("_", " "))


def stop_label(stop: dict[str, Any] | None) -> str:
    """'target met at 24,000 env steps', or '' for a run that has not stopped."""
    label = stop_reason(stop)
    if not label or stop is None:
        return label
    steps = stop.get("env_steps")
    return f"{label} at {steps:,} env steps" if isinstance(steps, int) else label


def target_of(job: dict[str, Any]) -> dict[str, Any] | None:
    """The stop rule with its source: the selection's (which knows whether it is the default),
    else the job's column (a job whose selection predates `target`)."""
    chosen = (job.get("selection") or {}).get("target")
    if chosen:
        return dict(chosen)
    column = job.get("target")
    return {**column, "source": "user"} if column else None


def budget_of(job: dict[str, Any]) -> dict[str, Any]:
    """The schedules' budget and the cap per restart, with where they came from and why; an old
    job's budget is its cap alone, given by the user."""
    given = job.get("budget") or {}
    proposal = (job.get("selection") or {}).get("budget") or {}
    cap = given.get("env_steps", proposal.get("cap"))
    return {
        "cap": cap,
        "schedule": given.get("schedule_env_steps") or proposal.get("env_steps") or cap,
        "source": proposal.get("source"),
        "source_label": BUDGET_SOURCES.get(proposal.get("source") or "", "the user's budget"),
        "expected": proposal.get("expected_env_steps"),
        "capped_by": proposal.get("capped_by"),
        "records": proposal.get("records") or [],
        "why": proposal.get("why"),
    }


def success_of(job: dict[str, Any]) -> dict[str, Any] | None:
    """The best validation success so far against the target, for a bar: None without a target."""
    progress = job.get("progress") or {}
    target = progress.get("target_success_rate") or (target_of(job) or {}).get("success_rate")
    if not target:
        return None
    best = progress.get("best_success_rate")
    return {
        "best": best,
        "target": target,
        "fraction": min(1.0, best / target) if best is not None else 0.0,
        "text": f"{percent(best)} of a {percent(target)} target"
        if best is not None
        else f"no validation point yet; target {percent(target)}",
    }


def stops_of(job: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """Each restart's stop, from its live run or, once the job is done, from its result."""
    out: dict[int, dict[str, Any]] = {}
    for r in (job.get("result") or {}).get("restarts") or []:
        if r.get("stop"):
            out[r["restart"]] = r["stop"]
    for r in (job.get("progress") or {}).get("runs") or []:
        if r.get("stop"):
            out[r["restart"]] = r["stop"]
    return out


def why_of(job: dict[str, Any]) -> list[tuple[str, str]]:
    """The selection's reasons, in the order of the choice (unknown keys after the known ones)."""
    why = (job.get("selection") or {}).get("why") or {}
    known = [(label, why[k]) for k, label in WHY_LABELS.items() if why.get(k)]
    return known + [(k.replace("_", " "), v) for k, v in why.items() if k not in WHY_LABELS and v]


def summary(job: dict[str, Any]) -> dict[str, Any]:
    """What the job page's templates read beside the job itself."""
    progress = job.get("progress") or {}
    return {
        "target": target_of(job),
        "budget": budget_of(job),
        "success": success_of(job),
        "eta": duration(progress.get("eta_s")) if progress.get("eta_s") is not None else None,
        "stops": stops_of(job),
        "recall": (job.get("result") or {}).get("recall"),
        "why": why_of(job),
    }
