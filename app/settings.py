"""One Settings object, read from the environment (documented in docs/guide.md, "Settings")."""

from __future__ import annotations

import ipaddress
import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_SECRET = "dev-only-not-secret"
# The queue a job's runs go to: the job queue (COGRL_QUEUE), or the gpu queue beside it.
RunDevice = Literal["cpu", "gpu"]
# A worker's torch device (COGRL_DEVICE): checked here by its form, since the API loads no
# torch; the worker checks that it has the device before it takes a run (learn.common).
DEVICE_FORM = re.compile(r"cpu|cuda(:[0-9]+)?")
# COGRL_ARTIFACT_STORE: "file", or s3://bucket/prefix (a bucket name as S3 allows it).
S3_FORM = re.compile(r"s3://([a-z0-9][a-z0-9.-]{1,61}[a-z0-9])(/[A-Za-z0-9._/-]*)?")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="COGRL_", extra="ignore")

    profile: Literal["development", "test", "production"] = "development"
    data_dir: Path = Path("data")
    database_url: str = Field(
        "", validation_alias=AliasChoices("DATABASE_URL", "COGRL_DATABASE_URL")
    )
    broker_url: str = Field("", validation_alias=AliasChoices("BROKER_URL", "COGRL_BROKER_URL"))
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535, validation_alias=AliasChoices("PORT", "COGRL_PORT"))
    secret_key: SecretStr = SecretStr(DEFAULT_SECRET)
    cors_origins: list[str] = []
    queue: str = "cogrl"

    # Who may call: "keys" (Bearer API keys or the session cookie) or "open" (no keys, loopback
    # only). Unset: open in development and test, keys in production (which refuses open).
    auth: Literal["keys", "open"] | None = None
    # Open mode answers only Hosts that are loopback names, and these (a name in /etc/hosts for
    # 127.0.0.1, say): any other is DNS rebinding (app.auth.service).
    allowed_hosts: list[str] = []
    session_max_age_s: int = Field(12 * 3600, ge=60, le=30 * 24 * 3600)
    # Requests per key (or per client address when open) per minute; 0 turns the limit off.
    # Counted in Redis (COGRL_RATE_LIMIT_URL, else the broker when it is Redis), in process otherwise.
    rate_limit_per_minute: int = Field(600, ge=0)
    rate_limit_url: str = ""
    # Seconds a key verified against the database is believed without asking again, per API
    # process (app.auth.keys); 0 asks on every request. A revocation is seen at once where the
    # rate limiter runs in Redis, within this window otherwise.
    key_cache_s: float = Field(2.0, ge=0, le=60)
    # Seconds the act route believes what it read of a policy (its ONNX file, owner, whether it
    # is published), per API process; 0 reads it on every step.
    policy_cache_s: float = Field(2.0, ge=0, le=60)

    # Limits on what a request may ask for.
    max_body_bytes: int = 64 * 1024
    # A request body not all there within this is answered 408 (app.middleware.BodyLimit).
    body_timeout_s: float = Field(30.0, gt=0, le=600)
    # Requests inside the app at once per API process; keep it below the pool (40, app.db).
    max_in_flight: int = Field(32, ge=1, le=40)
    # API processes `cogrl serve` starts (uvicorn's workers), to use more than one core. Each has
    # its own pool (40 connections, app.db), in-flight bound and /metrics counts; the rate limit
    # is shared only when it is counted in Redis.
    api_processes: int = Field(1, ge=1, le=32)
    max_env_steps: int = 5_000_000
    max_restarts: int = 16
    eval_episodes: int = Field(30, ge=1, le=1000)
    # Per API key (app.jobs.quotas; 0: off): runs queued or running, agent-steps they have left to
    # their caps (env steps x team size; 100 M is a day of one worker at the reference loop
    # speed), and jobs created in the last 24 h. Past one, a submit is 429.
    quota_runs_in_flight: int = Field(32, ge=0)
    quota_agent_steps: int = Field(100_000_000, ge=0)
    quota_jobs_per_day: int = Field(500, ge=0)
    # The workers' training-loop speed relative to the reference of docs/benchmarks.md
    # (bench-loop, one torch thread): 2 for workers twice as fast. Submit-time wall-time
    # estimates (app.library.budgets.wall_s) divide by it.
    worker_speed: float = Field(1.0, gt=0, le=1000)

    # Serving policies in the API process (POST /v1/policies/{id}/act, app/policies/inference.py).
    inference_threads: int = Field(1, ge=1, le=64, description="onnxruntime threads per call")
    inference_cache_bytes: int = Field(
        256 * 1024 * 1024, ge=0, description="ONNX files kept loaded per API process"
    )
    max_act_agents: int = Field(4096, ge=1, description="environments x agents in one act call")

    # Worker behaviour.
    worker_concurrency: int = 1
    # Where a worker trains: cpu, cuda or cuda:N (networks, replayed batches and updates; the
    # simulator stays on the CPU). `cogrl worker --queue gpu` sets cuda unless this is set.
    device: str = Field("cpu", description="the torch device a worker trains on")
    # The gpu queue (`<COGRL_QUEUE>-gpu`, consumed by `cogrl worker --queue gpu`): where the runs
    # of a job on device "gpu" go. `route_runs`: the device of jobs that do not name one (the
    # service's own jobs included); gpu sends them all there. `gpu_queue`: whether the API takes
    # jobs on device gpu (unset: only when route_runs is gpu); off, one is refused with a 422.
    route_runs: RunDevice = "cpu"
    gpu_queue: bool | None = None
    # Celery's task-sent event (Flower's "pending" state): one more Redis message on every send
    # of a run (docs/decisions.md, "A submit commits once"). Off, Flower shows a run from its
    # worker's receipt on; the database and /metrics show the queue either way.
    task_sent_events: bool = False
    torch_threads: int = Field(0, description="0: one per core of the worker's machine")
    job_time_limit_s: int = 6 * 3600
    # A thread beats every heartbeat_interval_s whatever training does; a run silent for
    # heartbeat_timeout_s is taken as lost and the reaper requeues it.
    heartbeat_interval_s: float = Field(10.0, gt=0)
    heartbeat_timeout_s: float = Field(60.0, gt=0)
    max_attempts: int = Field(3, ge=1)
    reaper_interval_s: float = Field(30.0, gt=0)
    # A queued run whose message is older than this and that the broker no longer holds is sent again.
    redispatch_after_s: float = Field(60.0, gt=0)
    # How long a worker waits for the database to come back before it gives up a claim, a result
    # or a requeue (progress, beats and checkpoints are skipped meanwhile and training goes on).
    # An hour outlasts a restart, a failover or a maintenance window; a result given up is not
    # lost work but a resume from the last checkpoint (docs/decisions.md, "One clock for liveness").
    db_patience_s: float = Field(3600.0, gt=0)
    # A run's training metrics are kept as a series: a row per report, at most this often (and
    # at every learning-curve point), so an hour's run keeps a few hundred (GET .../metrics).
    metrics_every_s: float = Field(10.0, gt=0, le=3600)
    # Runs also go to MLflow when set (sqlite:///..., file:..., http://...): params, metric
    # series and the ONNX file and trajectory picture (worker/tracking.py). Unset: off.
    mlflow_tracking_uri: str | None = None
    mlflow_experiment: str = Field("cogrl", min_length=1, max_length=256)

    # Where artifacts' bytes live (app/artifacts/store.py): "file" (under $COGRL_DATA_DIR/artifacts)
    # or s3://bucket/prefix on an S3-compatible service (the endpoint unset: AWS's). PostgreSQL
    # keeps each one's key, size and sha256.
    artifact_store: str = "file"
    s3_endpoint_url: str | None = None
    s3_access_key_id: str | None = None
    s3_secret_access_key: SecretStr | None = None
    s3_region: str | None = None
    # Episodes, pictures and attention maps of runs whose job is older than this (days) and that
    # no case points to are deleted by beat's pruning (app/artifacts/retention.py); unset: kept.
    # Checkpoints of finished runs are deleted whatever it says, policies never.
    retention_days: float | None = Field(None, gt=0)

    # A Server-Timing header on every response (app/timing.py). Unset: on, except in production.
    server_timing: bool | None = None

    # Cognitive control: beyond this scaled distance a case is not a neighbour.
    match_radius: float = Field(0.35, gt=0, le=1)
    # A warm start looks further: the nearest case of the same task within this distance lends
    # its policy (docs/decisions.md, "The warm start looks further than the choice"). At least
    # match_radius, so a case that lends its configuration can also lend its weights.
    warm_start_radius: float = Field(0.5, gt=0, le=1)

    # Offline self-learning (docs/cognition.md). Interval between cycles started by beat; 0 is
    # off. Unset, it is 3600 s, and 0 under the test profile (a test that wants it sets it).
    self_learning_interval_s: float | None = Field(None, ge=0)
    self_learning_budget_env_steps: int = Field(
        400_000,
        ge=100,
        description="training compute per cycle, env steps over every candidate restart",
    )
    self_learning_restarts: int = Field(3, ge=1, description="restarts per candidate")
    self_learning_cases: int = Field(4, ge=1, description="cases sampled per cycle")
    self_learning_candidates: int = Field(
        3, ge=1, description="candidates proposed per sampled case"
    )
    self_learning_stale_s: float = Field(
        7 * 86400, gt=0, description="age at which a case counts as fully due for a revisit"
    )
    self_learning_timeout_s: float = Field(
        24 * 3600, gt=0, description="a cycle still open after this is closed, its jobs cancelled"
    )

    @field_validator("device")
    @classmethod
    def _device(cls, value: str) -> str:
        value = value.strip().lower()
        if not DEVICE_FORM.fullmatch(value):
            raise ValueError(
                f"COGRL_DEVICE must be cpu, cuda or cuda:N (N a GPU's index), got {value!r}"
            )
        return value

    @field_validator("artifact_store")
    @classmethod
    def _artifact_store(cls, value: str) -> str:
        value = value.strip()
        if value != "file" and not S3_FORM.fullmatch(value):
            raise ValueError(
                f"COGRL_ARTIFACT_STORE must be 'file' or s3://bucket/prefix, got {value[:200]!r}"
            )
        return value

    @model_validator(mode="after")
    def _defaults(self) -> Settings:
        if self.warm_start_radius < self.match_radius:
            raise ValueError(
                f"warm_start_radius ({self.warm_start_radius}) must be at least match_radius "
                f"({self.match_radius}): a case that lends its configuration lends its policy too"
            )
        if not self.database_url:
            self.database_url = f"sqlite:///{self.data_dir.resolve() / 'cogrl.sqlite3'}"
        if not self.broker_url:
            self.broker_url = "filesystem://"
        if self.self_learning_interval_s is None:
            self.self_learning_interval_s = 0.0 if self.profile == "test" else 3600.0
        if self.server_timing is None:
            self.server_timing = self.profile != "production"
        if self.gpu_queue is None:
            self.gpu_queue = self.route_runs == "gpu"
        elif not self.gpu_queue and self.route_runs == "gpu":
            raise ValueError(
                "COGRL_ROUTE_RUNS=gpu sends every run to the gpu queue, which COGRL_GPU_QUEUE=false "
                "turns off: unset COGRL_GPU_QUEUE or route the runs to cpu"
            )
        if self.auth is None:
            self.auth = "keys" if self.profile == "production" else "open"
        if self.auth == "open" and not is_loopback(self.host):
            raise ValueError(
                f"COGRL_AUTH=open serves anyone who can reach it: refusing to bind {self.host}; "
                "bind 127.0.0.1 or create API keys and set COGRL_AUTH=keys"
            )
        if self.profile == "production":
            problems = []
            if self.auth == "open":
                problems.append("COGRL_AUTH may not be 'open'")
            if self.secret_key.get_secret_value() == DEFAULT_SECRET:
                problems.append("COGRL_SECRET_KEY still has its default value")
            elif len(self.secret_key.get_secret_value()) < 32:
                problems.append("COGRL_SECRET_KEY must be at least 32 characters")
            if any("*" in o or o == "null" for o in self.cors_origins):
                problems.append("COGRL_CORS_ORIGINS may not be '*', a wildcard or 'null'")
            if self.database_url.startswith("sqlite"):
                problems.append("DATABASE_URL must name a server database, not SQLite")
            if self.broker_url.startswith("filesystem"):
                problems.append(
                    "BROKER_URL must name a broker server, not the filesystem transport"
                )
            if self.artifact_store != "file" and not (
                self.s3_access_key_id
                and self.s3_secret_access_key
                and self.s3_secret_access_key.get_secret_value()
            ):
                problems.append(
                    f"COGRL_ARTIFACT_STORE={self.artifact_store} needs COGRL_S3_ACCESS_KEY_ID and "
                    "COGRL_S3_SECRET_ACCESS_KEY"
                )
            if problems:
                raise ValueError("production profile refuses to start: " + "; ".join(problems))
        return self

    @property
    def broker_dir(self) -> Path:
        return self.data_dir.resolve() / "broker"

    @property
    def artifact_dir(self) -> Path:
        """The file store's folder (COGRL_ARTIFACT_STORE=file)."""
        return self.data_dir.resolve() / "artifacts"

    @property
    def s3_bucket(self) -> str:
        match = S3_FORM.fullmatch(self.artifact_store)
        if match is None:
            raise ValueError("COGRL_ARTIFACT_STORE names no S3 bucket")
        return match.group(1)

    @property
    def s3_prefix(self) -> str:
        match = S3_FORM.fullmatch(self.artifact_store)
        return (match.group(2) or "").strip("/") if match else ""

    @property
    def embedded(self) -> bool:
        return self.database_url.startswith("sqlite") or self.broker_url.startswith("filesystem")

    @property
    def visibility_timeout_s(self) -> int:
        # Longer than the longest job, or Redis redelivers a running task (Celery docs).
        return self.job_time_limit_s + 3600

    @property
    def gpu_queue_name(self) -> str:
        """Where the runs of jobs on device gpu go: consumed by `cogrl worker --queue gpu`."""
        return f"{self.queue}-gpu"

    def run_queue(self, device: str) -> str:
        """The queue a job's runs are sent to, by the job's device (stored on the job)."""
        return self.gpu_queue_name if device == "gpu" else self.queue

    @property
    def run_queues(self) -> tuple[str, str]:
        """Every queue runs are sent to (the reaper looks into both)."""
        return self.queue, self.gpu_queue_name

    @property
    def housekeeping_queue(self) -> str:
        """Where beat's tasks go: consumed by `cogrl beat`, so a busy training pool never delays them."""
        return f"{self.queue}-housekeeping"

    @property
    def rate_limit_backend(self) -> str:
        if self.rate_limit_url:
            return self.rate_limit_url
        return (
            self.broker_url
            if self.broker_url.startswith(("redis://", "rediss://"))
            else "memory://"
        )

    def cores(self) -> int:
        return self.torch_threads or len(os.sched_getaffinity(0))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@lru_cache
def get_settings() -> Settings:
    return Settings()
