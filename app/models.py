"""The memory module of the paper as tables.

- specs: the data base D of submitted environment/task specs, deduplicated by a canonical hash
- algorithms: the algorithm and hyperparameter base (A, Lambda), mirrored from learn.registry
- cases, case_results: the cognitive case base [f(e, x), (a*, lambda*)] with outcome Y, and every
  result that ever competed for a case with the reason it was kept or not; case_events is the
  curation audit trail; library_state is the version the in-process matchers refresh on
- cycles, cycle_candidates: the offline self-learning process, one row per cycle and per candidate
- jobs, runs (one per restart), policies and artifacts: the online process and what it produced;
  policy_names and policy_tags are the policy registry's (a name's versions, a policy's tags)
"""

from __future__ import annotations

import enum
import uuid
from datetime import datetime
from typing import Any, Literal

from sqlalchemy import (
    BigInteger,
    Boolean,
    Connection,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    event,
    inspect,
    select,
    text,
)
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.orm import Mapped, Mapper, mapped_column, relationship

from app.db import Base, JSONType, UTCDateTime, utcnow
from sim.observation import VERSION as OBSERVATION_VERSION
from sim.spec import short_name


class JobStatus(enum.StrEnum):
    """A job's state; its members equal their strings, so the column and the JSON hold plain text."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


# A run goes through the same states as its job (app.jobs keeps both machines in step).
RunStatus = JobStatus


class CycleStatus(enum.StrEnum):
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


# Plain strings, for Literal types of query parameters and for templates.
JOB_STATUSES = tuple(s.value for s in JobStatus)
# A status as a query parameter: a Literal, so its schema and its 422 are those it always had.
JobStatusName = Literal[JOB_STATUSES]  # type: ignore[valid-type]
TERMINAL = (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)


def new_id() -> str:
    return uuid.uuid4().hex


class Spec(Base):
    __tablename__ = "specs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    hash: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(16))
    body: Mapped[dict[str, Any]] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Algorithm(Base):
    __tablename__ = "algorithms"

    name: Mapped[str] = mapped_column(String(32), primary_key=True)
    title: Mapped[str] = mapped_column(String(64))
    version: Mapped[int] = mapped_column(Integer, default=1)
    description: Mapped[str] = mapped_column(Text, default="")
    space: Mapped[list[dict[str, Any]]] = mapped_column(JSONType)
    defaults: Mapped[dict[str, Any]] = mapped_column(JSONType)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)


class Case(Base):
    __tablename__ = "cases"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    spec_id: Mapped[str] = mapped_column(ForeignKey("specs.id"), unique=True)
    feature_version: Mapped[int] = mapped_column(Integer)
    features: Mapped[dict[str, float]] = mapped_column(JSONType)
    algorithm: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSONType)
    score: Mapped[float] = mapped_column(Float)
    score_std: Mapped[float] = mapped_column(Float, default=0.0)
    # Score.lower of the incumbent: what cognitive control ranks neighbours by and cycles sample on.
    score_lower: Mapped[float] = mapped_column(Float, default=0.0)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSONType)  # aggregated outcome Y
    restarts: Mapped[int] = mapped_column(Integer)
    origin: Mapped[str] = mapped_column(
        String(16), default="online"
    )  # online|self_learning|seeded|imported
    status: Mapped[str] = mapped_column(
        String(16), default="active", index=True
    )  # active|quarantined
    best_result_id: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)
    improved_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    revisited_at: Mapped[datetime | None] = mapped_column(
        UTCDateTime, nullable=True
    )  # last self-learning cycle

    spec: Mapped[Spec] = relationship(lazy="joined")


class CaseResult(Base):
    __tablename__ = "case_results"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    case_id: Mapped[str] = mapped_column(ForeignKey("cases.id", ondelete="CASCADE"), index=True)
    job_id: Mapped[str | None] = mapped_column(ForeignKey("jobs.id"), nullable=True, unique=True)
    algorithm: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSONType)
    score: Mapped[float] = mapped_column(Float)
    score_std: Mapped[float] = mapped_column(Float)
    restarts: Mapped[int] = mapped_column(Integer)
    budget_env_steps: Mapped[int] = mapped_column(Integer)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSONType)
    outcome: Mapped[str] = mapped_column(
        String(16)
    )  # first|replaced|kept_incumbent|retested|imported
    reason: Mapped[str] = mapped_column(Text)
    # What produced it: the job's purpose, its selection (source, reason, neighbours), the cycle
    # and proposal for a self-learning candidate, the origin deployment for an imported one.
    provenance: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Job(Base):
    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    spec_id: Mapped[str] = mapped_column(ForeignKey("specs.id"), index=True)
    status: Mapped[str] = mapped_column(String(16), default=JobStatus.QUEUED, index=True)
    purpose: Mapped[str] = mapped_column(String(16), default="online")  # online|self_learning|seed
    algorithm: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSONType)
    selection: Mapped[dict[str, Any]] = mapped_column(JSONType)
    # The most env steps a restart may train (the stop rule may end it sooner), and the steps
    # its schedules run over (NULL: the same; app/library/budgets.py).
    budget_env_steps: Mapped[int] = mapped_column(Integer)
    schedule_env_steps: Mapped[int | None] = mapped_column(Integer, nullable=True)
    # The stop rule (schemas.TargetOut without its source); NULL: train to the cap.
    target: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    restarts: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer)
    eval_episodes: Mapped[int] = mapped_column(Integer)
    # Where its runs train: "cpu" (the job queue) or "gpu" (the gpu queue). Fixed when the job is
    # made, so every send of its runs (the API's, a requeue's, the reaper's) goes to one queue.
    device: Mapped[str] = mapped_column(String(8), default="cpu", server_default="cpu")
    result: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    owner: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    # Warm start: the runs start from this policy's weights (selection.warm_start says why).
    # use_alter: policies refer to jobs too, so this key is added after both tables exist.
    warm_start_policy_id: Mapped[str | None] = mapped_column(
        ForeignKey("policies.id", ondelete="SET NULL", use_alter=True), nullable=True, index=True
    )
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)

    spec: Mapped[Spec] = relationship(lazy="joined")
    runs: Mapped[list[Run]] = relationship(
        back_populates="job", order_by="Run.restart", lazy="selectin"
    )


class Run(Base):
    """One restart of a job: trained and evaluated on its own seed, possibly on its own host."""

    __tablename__ = "runs"
    __table_args__ = (UniqueConstraint("job_id", "restart"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    restart: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default=RunStatus.QUEUED, index=True)
    env_steps: Mapped[int] = mapped_column(Integer, default=0)
    updates: Mapped[int] = mapped_column(Integer, default=0)
    progress: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    curve: Mapped[list[dict[str, Any]]] = mapped_column(JSONType, default=list)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    wall_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    worker: Mapped[str | None] = mapped_column(String(255), nullable=True)
    checkpoint_id: Mapped[str | None] = mapped_column(
        ForeignKey("artifacts.id", ondelete="SET NULL"), nullable=True
    )
    dispatched_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)

    job: Mapped[Job] = relationship(back_populates="runs")


class RunMetric(Base):
    """One report of a run's training metrics (loss, epsilon, learning rate, ...), kept as a
    series instead of overwritten: a row per report at most every COGRL_METRICS_EVERY_S, so a
    run's history is bounded by its wall time (an hour's run: a few hundred rows)."""

    __tablename__ = "run_metrics"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    env_steps: Mapped[int] = mapped_column(Integer)
    updates: Mapped[int] = mapped_column(Integer)
    wall_s: Mapped[float] = mapped_column(Float)
    values: Mapped[dict[str, Any]] = mapped_column(JSONType)
    recorded_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Artifact(Base):
    """Bytes the API must serve whatever host the worker ran on: in the artifact store under
    `key` (app/artifacts/store.py), described here. `content` holds the bytes of rows written
    before the store, until `cogrl artifacts migrate` moves them (app.artifacts.service reads both)."""

    __tablename__ = "artifacts"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    kind: Mapped[str] = mapped_column(String(16))  # checkpoint|policy|episode|picture
    media_type: Mapped[str] = mapped_column(String(64))
    filename: Mapped[str] = mapped_column(String(128))
    size: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    key: Mapped[str | None] = mapped_column(String(255), nullable=True, unique=True, index=True)
    content: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    job_id: Mapped[str | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="CASCADE"), nullable=True, index=True
    )
    run_id: Mapped[str | None] = mapped_column(String(32), nullable=True, index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class PolicyRecord(Base):
    """A trained, evaluated policy: the weights of one run. Named apart from the evaluation
    protocol sim.evaluation.Policy (a callable that acts), which is another thing.

    In the registry a policy has a name (by default its scenario's short name, sim.spec.short_name)
    and a version that counts up per name in the order policies get it: given when the row is
    inserted and again when the name changes (the events below, through policy_names)."""

    __tablename__ = "policies"
    __table_args__ = (UniqueConstraint("name", "version"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(64))
    version: Mapped[int] = mapped_column(Integer)
    run_id: Mapped[str] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), unique=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    spec_id: Mapped[str] = mapped_column(ForeignKey("specs.id"))
    algorithm: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSONType)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSONType)
    artifact_id: Mapped[str] = mapped_column(ForeignKey("artifacts.id"))
    # sim.observation.VERSION when it was trained (a new row is today's): another version's
    # policy cannot act or start a run. Rows from before the column saw version 1.
    observation: Mapped[int] = mapped_column(
        Integer, default=OBSERVATION_VERSION, server_default=text("1")
    )
    # Set: every key may read these weights and start from them; NULL: its job's owner's (and
    # the admins') alone. Set by an admin, or at birth by the service (app.policies.service.born_published).
    published_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    # Who published it: an admin's key id, "local" (the open principal) or "service".
    published_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)

    tag_rows: Mapped[list[PolicyTag]] = relationship(
        cascade="all, delete-orphan", order_by="PolicyTag.tag", passive_deletes=True
    )

    @property
    def tags(self) -> list[str]:
        """The policy's tags, in alphabetical order (a set: app.policies.service.set_tags)."""
        return [t.tag for t in self.tag_rows]


class PolicyTag(Base):
    """One tag of one policy: rows, so that a listing filters by tag through an index on
    SQLite and PostgreSQL alike."""

    __tablename__ = "policy_tags"

    policy_id: Mapped[str] = mapped_column(
        ForeignKey("policies.id", ondelete="CASCADE"), primary_key=True
    )
    tag: Mapped[str] = mapped_column(String(32), primary_key=True, index=True)


class PolicyName(Base):
    """A policy name and the last version given under it: the counter that makes versions race-safe.
    Taking a version is one upsert that holds this row's lock until the transaction ends, so two
    policies named alike at once get two versions, in the order their transactions commit. A version
    once given is never given again, not even after its policy is renamed."""

    __tablename__ = "policy_names"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    versions: Mapped[int] = mapped_column(Integer)


def next_policy_version(connection: Connection, name: str, count: int = 1) -> int:
    """The next version under `name` (1 for a new name), taken for the caller's transaction; with
    `count`, the first of that many in a row (a bulk insert's)."""
    insert = pg_insert if connection.dialect.name == "postgresql" else sqlite_insert
    stmt = (
        insert(PolicyName)
        .values(name=name, versions=count)
        .on_conflict_do_update(
            index_elements=[PolicyName.name], set_={"versions": PolicyName.versions + count}
        )
        .returning(PolicyName.versions)
    )
    return int(connection.execute(stmt).scalar_one()) - count + 1


@event.listens_for(PolicyRecord, "before_insert")
def _name_and_version(_: Mapper[Any], connection: Connection, policy: PolicyRecord) -> None:
    """Every new policy gets a name (its scenario's short name, unless one was given) and the next
    version under it, whoever inserts it: a worker's run, an import, a test."""
    if not policy.name:
        body = connection.scalar(select(Spec.body).where(Spec.id == policy.spec_id))
        policy.name = short_name(body or {})
    if policy.version is None:
        policy.version = next_policy_version(connection, policy.name)


@event.listens_for(PolicyRecord, "before_update")
def _version_of_new_name(_: Mapper[Any], connection: Connection, policy: PolicyRecord) -> None:
    """A renamed policy takes the next version under its new name."""
    history = inspect(policy).attrs.name.history
    if history.has_changes() and not inspect(policy).attrs.version.history.has_changes():
        policy.version = next_policy_version(connection, policy.name)


class CaseEvent(Base):
    """The curation audit trail: who quarantined, restored or imported a case, when and why."""

    __tablename__ = "case_events"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    case_id: Mapped[str] = mapped_column(ForeignKey("cases.id", ondelete="CASCADE"), index=True)
    action: Mapped[str] = mapped_column(String(16))  # quarantine|restore|import
    actor: Mapped[str] = mapped_column(String(64))
    reason: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class LibraryState(Base):
    """One row: changes whenever a case does, so every process knows when to refresh its matcher.

    `token` is random per change (not only a counter): a rolled-back change restores an older
    token that no matcher can mistake for the state it loaded inside that transaction.
    """

    __tablename__ = "library_state"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[int] = mapped_column(Integer)
    token: Mapped[str] = mapped_column(String(32))
    changed_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class LibraryChange(Base):
    """One row per library change (`LibraryState.version`): which cases it touched, so a matcher
    can update its matrix from those rows alone (app.library.matcher).

    The version is taken under library_state's row lock and committed with the change, so versions
    commit in order and without gaps; `token` ties a row to the state a matcher saw, so a matrix
    loaded inside a rolled-back transaction never matches a committed row. `case_ids` null means the
    change is not itemised (a bulk write): every matcher reloads in full. Old rows are pruned.
    """

    __tablename__ = "library_changes"

    version: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    token: Mapped[str] = mapped_column(String(32))
    case_ids: Mapped[list[str] | None] = mapped_column(JSONType, nullable=True)
    changed_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Cycle(Base):
    """One offline self-learning cycle: what it sampled, tried, kept and why."""

    __tablename__ = "cycles"
    # At most one running cycle, whatever the number of beat and worker processes: the database
    # refuses a second one (on SQLite as on PostgreSQL); app.self_learning.service also takes an
    # advisory lock on PostgreSQL so two starters do not both do the sampling work.
    __table_args__ = (
        Index(
            "uq_cycles_running",
            "status",
            unique=True,
            postgresql_where=text("status = 'running'"),
            sqlite_where=text("status = 'running'"),
        ),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    status: Mapped[str] = mapped_column(String(16), default=CycleStatus.RUNNING)
    trigger: Mapped[str] = mapped_column(String(16))  # beat|api
    actor: Mapped[str] = mapped_column(String(64))
    plan: Mapped[dict[str, Any]] = mapped_column(
        JSONType
    )  # budget, restarts, env steps, fixed hyperparameters
    budget_env_steps: Mapped[int] = mapped_column(Integer)
    spent_env_steps: Mapped[int] = mapped_column(Integer, default=0)
    sampled: Mapped[list[dict[str, Any]]] = mapped_column(JSONType, default=list)
    kept: Mapped[list[dict[str, Any]]] = mapped_column(JSONType, default=list)
    summary: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)

    candidates: Mapped[list[CycleCandidate]] = relationship(
        back_populates="cycle", order_by="CycleCandidate.position", lazy="selectin"
    )


class CycleCandidate(Base):
    """One (a, lambda) a cycle proposed for one case, trained as a job of its own."""

    __tablename__ = "cycle_candidates"

    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    cycle_id: Mapped[str] = mapped_column(ForeignKey("cycles.id", ondelete="CASCADE"), index=True)
    position: Mapped[int] = mapped_column(Integer)
    case_id: Mapped[str] = mapped_column(ForeignKey("cases.id", ondelete="CASCADE"), index=True)
    job_id: Mapped[str | None] = mapped_column(
        ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True, unique=True
    )
    # retest|intensify|neighbour|transfer|algorithm|tpe (app.library.proposals)
    source: Mapped[str] = mapped_column(String(16))
    algorithm: Mapped[str] = mapped_column(String(32))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSONType)
    why: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    cycle: Mapped[Cycle] = relationship(back_populates="candidates")


class ApiKey(Base):
    """An API key: only its SHA-256 is kept; `id` is the public part printed inside the key itself."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(
        String(32), primary_key=True, default=lambda: uuid.uuid4().hex[:16]
    )
    name: Mapped[str] = mapped_column(String(64), default="")
    scope: Mapped[str] = mapped_column(String(16))  # read|submit|admin
    hash: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    last_used_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class ScheduleTick(Base):
    """One tick of a beat-scheduled task, claimed once: two beats or a restarted one run it once."""

    __tablename__ = "schedule_ticks"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    slot: Mapped[int] = mapped_column(
        BigInteger, primary_key=True
    )  # floor(epoch seconds / interval)
    claimed_by: Mapped[str] = mapped_column(String(255))
    claimed_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class IdempotencyKey(Base):
    """An `Idempotency-Key` of `POST /v1/jobs`, per principal: the same key and body give the same job.

    The primary key is (principal, key), so two concurrent requests with one key cannot both
    insert: the loser's transaction (and the job it made) rolls back and it answers the winner's job.
    """

    __tablename__ = "idempotency_keys"

    principal: Mapped[str] = mapped_column(
        String(32), primary_key=True
    )  # the API key's id; "local" when open
    key: Mapped[str] = mapped_column(String(255), primary_key=True)
    body_hash: Mapped[str] = mapped_column(String(64))  # SHA-256 of the canonical validated body
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime, index=True)
