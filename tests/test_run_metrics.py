"""A run's training metrics are kept as a series (GET /v1/jobs/{id}/metrics), and a run goes to
MLflow when a tracking URI is set: params, metric series and its files, through a real worker
into a real MLflow store (SQLite)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx
import pytest

from app.jobs import runs as job_runs
from app.jobs import service as jobs
from app.jobs.schemas import JobIn
from app.models import RunMetric
from tests.conftest import TINY_HP, new_stack, wait_for
from worker.tracking import Tracker, flat_params


def test_a_report_keeps_a_row_only_for_the_runs_holder(db: Any) -> None:
    job = jobs.create_job(db, JobIn(preset="formation-5", budget={"env_steps": 1000}).submission())
    (run,) = job.runs
    assert job_runs.claim_run(db, run.id, "w-a:1:aa") is not None
    progress = {"fraction": 0.1, "wall_s": 1.5}
    job_runs.record_progress(db, run.id, "w-a:1:aa", 100, 4, progress, {"loss": 0.5})
    job_runs.record_progress(db, run.id, "w-a:1:aa", 200, 8, progress)  # a report not kept
    job_runs.record_progress(db, run.id, "w-b:2:bb", 300, 9, progress, {"loss": 0.1})  # not its
    db.flush()
    rows = db.query(RunMetric).filter_by(run_id=run.id).all()
    assert [(r.env_steps, r.updates, r.wall_s, r.values) for r in rows] == [
        (100, 4, 1.5, {"loss": 0.5})
    ]


def test_params_are_flat_strings_and_a_broken_tracker_is_left_behind(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    flat = flat_params("", {"hp": {"lr": 0.001, "credit": "own"}, "seed": 3}, {})
    assert flat == {"hp.lr": "0.001", "hp.credit": "own", "seed": "3"}
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")  # fail at once, not after backoff
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "2")
    tracker = Tracker("http://127.0.0.1:9", "cogrl", "r" * 32)  # nothing listens there
    tracker.start("x", {}, {"algorithm": "crl_cbam"})
    assert tracker.failed and "training goes on without it" in caplog.text
    tracker.metrics({"loss": 1.0}, 10)  # no-ops from now on, and no second warning
    tracker.finish("FINISHED", {"policy.onnx": b"x"})
    assert caplog.text.count("MLflow") == 1


@pytest.mark.e2e
def test_a_job_keeps_its_series_and_lands_in_mlflow(tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    store = f"sqlite:///{tmp_path}/mlflow.db"
    # Artifacts of a SQLite store go under the worker's ./mlruns unless the experiment says where.
    MlflowClient(tracking_uri=store).create_experiment(
        "cogrl", artifact_location=(tmp_path / "artifacts").as_uri()
    )
    with new_stack(
        tmp_path, COGRL_METRICS_EVERY_S="0.05", COGRL_MLFLOW_TRACKING_URI=store
    ) as stack:
        stack.start_api()
        stack.start_worker()
        body = {
            "preset": "formation-5",
            "algorithm": "crl_cbam",
            "hyperparameters": TINY_HP,
            "budget": {"env_steps": 600},
            "eval_episodes": 2,
        }
        job = httpx.post(f"{stack.url}/v1/jobs", json=body, timeout=30).json()

        def finished() -> dict | None:
            j = httpx.get(f"{stack.url}/v1/jobs/{job['id']}", timeout=10).json()
            return j if j["status"] in ("succeeded", "failed", "cancelled") else None

        done = wait_for(finished, 240, 0.3, "the job to finish")
        assert done["status"] == "succeeded", (done["error"], stack.log("worker")[-3000:])
        metrics = httpx.get(f"{stack.url}/v1/jobs/{job['id']}/metrics", timeout=10).json()
    (restart,) = metrics["restarts"]
    series = restart["series"]
    steps = [p["env_steps"] for p in series]
    assert len(series) >= 3 and steps == sorted(steps) and steps[-1] == 600, steps
    assert all("epsilon" in p["values"] for p in series)
    assert series[0]["values"]["epsilon"] > series[-1]["values"]["epsilon"]  # the schedule ran

    client = MlflowClient(tracking_uri=store)
    experiment = client.get_experiment_by_name("cogrl")
    assert experiment is not None
    (run,) = client.search_runs([experiment.experiment_id])
    assert run.info.status == "FINISHED" and run.data.tags["cogrl.job_id"] == job["id"]
    assert run.data.params["algorithm"] == "crl_cbam"
    assert run.data.params["hyperparameters.hidden"] == str(TINY_HP["hidden"])
    assert run.data.params["scenario.n_agents"] == "5"
    assert run.data.params["selection.source"] == "user"
    epsilon = client.get_metric_history(run.info.run_id, "epsilon")
    assert [m.step for m in epsilon] == steps
    curve = client.get_metric_history(run.info.run_id, "validation/success_rate")
    assert curve and all(0 <= m.value <= 100 for m in curve)
    files = {f.path for f in client.list_artifacts(run.info.run_id)}
    assert files == {"policy.onnx", "trajectory.png"}
