"""GET /metrics: what an operator's Prometheus scrapes (docs/guide.md, "Metrics for Prometheus").

Two kinds of figure, with different scopes:

- **Per process**: request counts and latencies, counted by app.middleware.RequestMetrics in the
  process that served them, and the process's own CPU, memory and collector figures
  (prometheus_client's default collectors). The API may run several processes (replicas): each
  exposes only its own requests, so scrape every process as its own target and sum in PromQL; a
  scrape that goes through a load balancer reads whichever process answers, and its counters jump.
  They start at zero when the process does (Prometheus's `rate()` handles the reset).
- **From the database and the broker, read at scrape time**: jobs and runs by state, finished
  runs' wall time, workers' heartbeats, artifact bytes (one GROUP BY query each) and the queues'
  depth (app.queue). They describe the deployment, not the process, so every process answers
  the same; keep one target's series, or `max` them, not `sum`.

Labels are bounded: a route is its path template (`/v1/jobs/{job_id}`), never the raw path, and
paths no route takes share `unmatched`; statuses, methods, states and kinds are short fixed sets.
The one label that changes over time is `worker` (host:pid:nonce), only for runs running now.

Needs the admin scope with keys (`COGRL_AUTH=keys`); open mode (loopback only) answers it like
every route. Not in the OpenAPI schema: it is text for Prometheus, not part of the JSON API.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response
from prometheus_client import (
    REGISTRY,
    CollectorRegistry,
    Counter,
    Histogram,
    disable_created_metrics,
)
from prometheus_client.exposition import CONTENT_TYPE_PLAIN_0_0_4, generate_latest
from prometheus_client.metrics_core import GaugeHistogramMetricFamily, GaugeMetricFamily, Metric
from sqlalchemy import case, func, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from app import queue
from app.artifacts.service import ArtifactKind
from app.auth.service import Admin
from app.db import db_ago, db_now
from app.deps import SessionDep
from app.models import Artifact, Job, JobStatus, Run, RunStatus

log = logging.getLogger("cogrl")
router = APIRouter()
# No `_created` series: in the text format each is one more gauge beside every label set of every
# counter and histogram, doubling the series for a start time the process figures already have.
disable_created_metrics()

# Request latency: from a few milliseconds (reads) to the 30 s a request may wait for its body or
# an in-flight slot (app.middleware).
LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
# A run's wall time: seconds (a recall) to the 6 h time limit (COGRL_JOB_TIME_LIMIT_S).
WALL_BUCKETS = (10.0, 30.0, 60.0, 300.0, 600.0, 1800.0, 3600.0, 7200.0, 14400.0, 21600.0)
# Finished runs' wall time covers the runs finished this long ago or less.
WALL_WINDOW_S = 24 * 3600


class HttpMetrics:
    """One app's request counters (one per process in production; a test's app has its own)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "cogrl_http_requests",
            "HTTP requests this API process answered, by method, route template and status",
            ["method", "route", "status"],
            registry=self.registry,
        )
        # Without the status: a series per bucket, route and method is enough, and the counter
        # above has the statuses.
        self.duration = Histogram(
            "cogrl_http_request_duration_seconds",
            "Time from a request's arrival to its last byte, in this API process, by method and "
            "route template",
            ["method", "route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )

    def record(self, method: str, route: str, status: int, seconds: float) -> None:
        self.requests.labels(method, route, str(status)).inc()
        self.duration.labels(method, route).observe(seconds)


def _by_state(name: str, doc: str, states: Iterable[str], rows: Iterable[Any]) -> Metric:
    """A gauge per state, every known state present (0 when no row has it)."""
    counts = dict.fromkeys(states, 0) | {str(s): int(n) for s, n in rows}
    family = GaugeMetricFamily(name, doc, labels=["status"])
    for state, n in sorted(counts.items()):
        family.add_metric([state], n)
    return family


class DeploymentCollector:
    """The figures read from the database and the broker at each scrape, on the request's session.

    A source that cannot be read is left out of this scrape (and `cogrl_metrics_source_up` says
    which), so the request counters are still scraped while the database or Redis is down."""

    def __init__(self, session: Session) -> None:
        self.session = session

    def collect(self) -> Iterator[Metric]:
        up = GaugeMetricFamily(
            "cogrl_metrics_source_up",
            "1 when this scrape could read the source (database, broker), else 0",
            labels=["source"],
        )
        families: list[Metric] = []
        try:
            families = list(self._database())
        except SQLAlchemyError as exc:
            log.warning("metrics: the database could not be read (%s)", type(exc).__name__)
            self.session.rollback()
            up.add_metric(["database"], 0)
        else:
            up.add_metric(["database"], 1)
        yield from families
        try:
            depths = queue.queue_depths()
        except Exception as exc:  # redis and the filesystem raise several families
            log.warning("metrics: the broker could not be read (%s)", type(exc).__name__)
            depths = None
            up.add_metric(["broker"], 0)
        else:
            up.add_metric(["broker"], 1)
        if depths is not None:
            family = GaugeMetricFamily(
                "cogrl_queue_messages",
                "Messages waiting in the broker for a worker, by queue (COGRL_QUEUE and its "
                "housekeeping queue); runs a worker holds are not counted",
                labels=["queue"],
            )
            for name, n in depths.items():
                family.add_metric([name], n)
            yield family
        yield up

    def _database(self) -> Iterator[Metric]:
        s = self.session
        yield _by_state(
            "cogrl_jobs",
            "Jobs by status (the jobs table, read at scrape time)",
            (v.value for v in JobStatus),
            s.execute(select(Job.status, func.count()).group_by(Job.status)),
        )
        yield _by_state(
            "cogrl_runs",
            "Runs (a job's restarts) by status (the runs table, read at scrape time)",
            (v.value for v in RunStatus),
            s.execute(select(Run.status, func.count()).group_by(Run.status)),
        )
        yield self._wall_time()
        heart = GaugeMetricFamily(
            "cogrl_worker_heartbeat_age_seconds",
            "Seconds since the oldest heartbeat of the runs each worker process is running, by "
            "the database's clock (a run is lost after COGRL_HEARTBEAT_TIMEOUT_S)",
            labels=["worker"],
        )
        beats = s.execute(
            select(Run.worker, func.min(Run.heartbeat_at), db_now())
            .where(Run.status == RunStatus.RUNNING)
            .group_by(Run.worker)
        )
        for worker, oldest, now in beats:
            if oldest is not None:
                heart.add_metric([worker or "unknown"], (now - oldest).total_seconds())
        yield heart
        stored = {
            str(kind): (int(size or 0), int(n))
            for kind, size, n in s.execute(
                select(Artifact.kind, func.sum(Artifact.size), func.count()).group_by(Artifact.kind)
            )
        }
        stored = {k.value: (0, 0) for k in ArtifactKind} | stored
        size = GaugeMetricFamily(
            "cogrl_artifact_bytes", "Bytes stored in the artifacts table, by kind", labels=["kind"]
        )
        count = GaugeMetricFamily("cogrl_artifacts", "Artifacts stored, by kind", labels=["kind"])
        for kind, (total, n) in sorted(stored.items()):
            size.add_metric([kind], total)
            count.add_metric([kind], n)
        yield size
        yield count

    def _wall_time(self) -> Metric:
        """Runs finished in the last 24 h by their wall time (runs.wall_s), as a gauge histogram:
        recomputed at every scrape over a sliding window, so its buckets may go down and are read
        as they are (histogram_quantile without rate())."""
        cumulative = [func.sum(case((Run.wall_s <= bound, 1), else_=0)) for bound in WALL_BUCKETS]
        rows = self.session.execute(
            select(Run.status, func.count(), func.sum(Run.wall_s), *cumulative)
            .where(Run.finished_at >= db_ago(WALL_WINDOW_S), Run.wall_s.is_not(None))
            .group_by(Run.status)
        )
        family = GaugeHistogramMetricFamily(
            "cogrl_run_wall_seconds",
            "Wall time of the runs finished in the last 24 h, by status (runs.wall_s; read at "
            "scrape time, not a counter)",
            labels=["status"],
        )
        for status, n, total, *under in rows:
            buckets = [(str(b), float(c or 0)) for b, c in zip(WALL_BUCKETS, under)]
            family.add_metric([status], [*buckets, ("+Inf", float(n))], float(total or 0.0))
        return family


class _Scrape:
    """What one GET /metrics shows: this process's collectors, then the deployment's."""

    def __init__(self, *parts: Any) -> None:
        self.parts = parts

    def collect(self) -> Iterator[Metric]:
        for part in self.parts:
            yield from part.collect()


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request, _: Admin, session: SessionDep) -> Response:
    """The Prometheus text format (0.0.4, which every Prometheus reads)."""
    http = getattr(request.app.state, "http_metrics", None)
    parts: list[Any] = [REGISTRY, DeploymentCollector(session)]
    if http is not None:
        parts.insert(0, http.registry)
    return Response(generate_latest(_Scrape(*parts)), media_type=CONTENT_TYPE_PLAIN_0_0_4)
