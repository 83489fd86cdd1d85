"""Runs in MLflow, when COGRL_MLFLOW_TRACKING_URI is set: a restart is one MLflow run (its
attempts resume it, found by the tag `cogrl.run_id`) with its params (algorithm,
hyperparameters, scenario, how the configuration was selected), its metric series (loss,
epsilon and the other training metrics at every kept report, validation success and reward at
every curve point, all stepped by env steps) and, at the end, its ONNX file and trajectory
picture.

A tracker is a mirror of what the database keeps, never a place training depends on: an
unreachable or broken tracking server is logged once and the run trains on without it.
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from app.models import Job, Run
from app.settings import get_settings
from worker.export import ExportFiles
from worker.recording import EpisodeFiles

log = logging.getLogger("cogrl.worker")

# MLflow's limits on what one param holds; longer values are cut, with a mark.
PARAM_CHARS = 6000
EVALUATION_KEYS = ("success_rate", "mean_reward", "mean_steps", "collisions", "final_distance")


def flat_params(prefix: str, value: Any, out: dict[str, str]) -> dict[str, str]:
    """Nested params as MLflow's flat `a.b` keys, every value a string."""
    if isinstance(value, Mapping):
        for k, v in value.items():
            flat_params(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        text = str(value)
        out[prefix] = text if len(text) <= PARAM_CHARS else text[: PARAM_CHARS - 1] + "…"
    return out


class Tracker:
    """One restart's MLflow run. Every method is a no-op after a failure (logged once)."""

    def __init__(self, uri: str, experiment: str, run_id: str) -> None:
        from mlflow.tracking import MlflowClient

        self.client = MlflowClient(tracking_uri=uri)
        self.cogrl_run_id = run_id
        self.mlflow_run_id: str | None = None
        self.failed = False
        self.experiment = experiment

    def _guard(self, what: str, fn: Any, *args: Any, **kwargs: Any) -> Any:
        if self.failed:
            return None
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # a tracker is a mirror: training goes on without it
            self.failed = True
            log.warning(
                "MLflow %s failed for run %s (%s: %s); training goes on without it",
                what,
                self.cogrl_run_id,
                type(exc).__name__,
                str(exc)[:200],
            )
            return None

    def start(self, name: str, tags: dict[str, str], params: dict[str, Any]) -> None:
        """Open (or, for a resumed attempt, find again) this restart's MLflow run."""
        self._guard("start", self._start, name, tags, params)

    def _start(self, name: str, tags: dict[str, str], params: dict[str, Any]) -> None:
        from mlflow.entities import Param

        found = self.client.get_experiment_by_name(self.experiment)
        experiment_id = (
            found.experiment_id if found else self.client.create_experiment(self.experiment)
        )
        earlier = self.client.search_runs(
            [experiment_id], filter_string=f"tags.`cogrl.run_id` = '{self.cogrl_run_id}'"
        )
        if earlier:
            self.mlflow_run_id = earlier[0].info.run_id
            self.client.update_run(self.mlflow_run_id, status="RUNNING")
            return  # its params were logged by the first attempt (MLflow refuses to change them)
        run = self.client.create_run(
            experiment_id, tags={"cogrl.run_id": self.cogrl_run_id, **tags}, run_name=name
        )
        self.mlflow_run_id = run.info.run_id
        flat = flat_params("", params, {})
        self.client.log_batch(
            self.mlflow_run_id, params=[Param(k, v) for k, v in sorted(flat.items())]
        )

    def metrics(self, values: Mapping[str, float | None], step: int) -> None:
        """Training metrics (and evaluation points) at `step` env steps; None values are left out."""
        self._guard("log", self._metrics, values, step)

    def _metrics(self, values: Mapping[str, float | None], step: int) -> None:
        from mlflow.entities import Metric

        if self.mlflow_run_id is None:
            return
        now = int(time.time() * 1000)
        batch = [Metric(k, float(v), now, step) for k, v in values.items() if v is not None]
        if batch:
            self.client.log_batch(self.mlflow_run_id, metrics=batch)

    def evaluation(self, point: Mapping[str, Any], step: int) -> None:
        """A learning-curve point as `validation/<metric>` series."""
        self.metrics({f"validation/{k}": point.get(k) for k in EVALUATION_KEYS if k in point}, step)

    def finish(self, status: str, files: Mapping[str, bytes] | None = None) -> None:
        """Close the MLflow run (FINISHED, FAILED or KILLED), with the named files as artifacts."""
        self._guard("finish", self._finish, status, files or {})

    def _finish(self, status: str, files: Mapping[str, bytes]) -> None:
        if self.mlflow_run_id is None:
            return
        with tempfile.TemporaryDirectory(prefix="cogrl-mlflow-") as tmp:
            for name, content in files.items():
                path = Path(tmp) / name
                path.write_bytes(content)
                self.client.log_artifact(self.mlflow_run_id, str(path))
        self.client.set_terminated(self.mlflow_run_id, status=status)


def tracker_for(uri: str | None, experiment: str, run_id: str) -> Tracker | None:
    """A tracker when COGRL_MLFLOW_TRACKING_URI is set and mlflow is installed; else None."""
    if not uri:
        return None
    try:
        return Tracker(uri, experiment, run_id)
    except ImportError:
        log.warning(
            "COGRL_MLFLOW_TRACKING_URI is set but mlflow is not installed "
            "(pip install 'cogrl[mlflow]'); runs are not tracked"
        )
        return None


def start_tracking(job: Job, run: Run) -> Tracker | None:
    """This restart's tracker, started with its params, when tracking is on."""
    settings = get_settings()
    tracker = tracker_for(settings.mlflow_tracking_uri, settings.mlflow_experiment, run.id)
    if tracker is None:
        return None
    selection = job.selection or {}
    neighbours = selection.get("neighbours") or []
    tracker.start(
        name=f"{job.id[:8]}-r{run.restart}",
        tags={
            "cogrl.job_id": job.id,
            "cogrl.restart": str(run.restart),
            "cogrl.algorithm": job.algorithm,
            "cogrl.purpose": job.purpose,
        },
        params={
            "algorithm": job.algorithm,
            "hyperparameters": job.hyperparameters,
            "scenario": job.spec.body,
            "selection": {
                "source": selection.get("source"),
                "reason": selection.get("reason"),
                "confidence": selection.get("confidence"),
                "case_id": neighbours[0].get("case_id") if neighbours else None,
                "warm_start_policy_id": job.warm_start_policy_id,
            },
            "budget": {"cap": job.budget_env_steps, "schedules": job.schedule_env_steps},
            "target": job.target,
            "seed": run.seed,
        },
    )
    return tracker


def tracked_files(
    exports: ExportFiles | str | None, episode: EpisodeFiles | None
) -> dict[str, bytes]:
    """What a finished run sends to the tracker: its ONNX file and its trajectory picture."""
    files: dict[str, bytes] = {}
    if isinstance(exports, ExportFiles):
        files["policy.onnx"] = exports.onnx
    if episode is not None and "png" in episode.pictures:
        files["trajectory.png"] = episode.pictures["png"]
    return files
