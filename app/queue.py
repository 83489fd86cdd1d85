"""The Celery application both sides share: the API sends run ids, workers execute them.

Celery only carries ids; the database owns every state. Settings follow Celery's reliability
advice (docs/references.md, "Celery reliability"): late acks, requeue on a lost worker, prefetch 1, and a visibility
timeout longer than the longest job. A message the broker loses (a Redis restarted without
persistence, the filesystem broker's read-time delete, a worker killed before it claimed its
run) is found by the reaper, which compares the queued runs in the database with what the
broker still holds (`held_runs`) and sends the missing ones again.

Runs go to one of two queues by their job's `device`: the job queue (COGRL_QUEUE) or the gpu
queue beside it (`<COGRL_QUEUE>-gpu`, `cogrl worker --queue gpu`); every send of a run, the
reaper's too, reads the job's, so a run never changes queue.
"""

from __future__ import annotations

import base64
import json
import logging
import time
from dataclasses import dataclass, field
from datetime import timedelta
from functools import lru_cache
from typing import Any, cast

from celery import Celery

from app.errors import InvalidField
from app.settings import RunDevice, Settings, get_settings

log = logging.getLogger("cogrl")
TRAIN_RUN = "cogrl.train_run"
REAP = "cogrl.reap"
SELF_LEARNING_START = "cogrl.self_learning_start"
SELF_LEARNING_ADVANCE = "cogrl.self_learning_advance"
EXPORT_POLICY = "cogrl.export_policy"
PRUNE_ARTIFACTS = "cogrl.prune_artifacts"
# How often beat prunes the artifact store (app/artifacts/retention.py).
PRUNE_INTERVAL_S = 3600.0
# A policy's conversion is asked for again only after this long (the message may have been lost).
_EXPORT_RESEND_S = 30.0
_export_sent: dict[str, float] = {}
# After a failed send, later sends skip the broker for this long (the reaper sends them instead),
# so a broker outage costs one slow submit, not one per request.
_SEND_BACKOFF_S = 5.0
_send_down_until = 0.0


def make_celery(settings: Settings) -> Celery:
    app = Celery("cogrl", broker=settings.broker_url)
    transport: dict = {}
    if settings.broker_url.startswith("filesystem"):
        folder = settings.broker_dir
        for sub in ("queue", "processed", "control"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
        transport = {
            "data_folder_in": str(folder / "queue"),
            "data_folder_out": str(folder / "queue"),
            "processed_folder": str(folder / "processed"),
            "control_folder": str(folder / "control"),
        }
    else:
        transport = {"visibility_timeout": settings.visibility_timeout_s}
    app.conf.update(
        task_default_queue=settings.queue,
        # Housekeeping has its own queue, consumed by `cogrl beat`: a pool busy with hours of
        # training must never hold up the reaper that rescues its lost runs.
        task_routes={
            name: {"queue": settings.housekeeping_queue}
            for name in (REAP, SELF_LEARNING_START, SELF_LEARNING_ADVANCE, PRUNE_ARTIFACTS)
        },
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_ignore_result=True,
        worker_prefetch_multiplier=1,
        # A broker that drops its connection does not stop training: the database owns the run.
        worker_cancel_long_running_tasks_on_connection_loss=False,
        task_time_limit=settings.job_time_limit_s + 300,
        task_soft_time_limit=settings.job_time_limit_s,
        broker_transport_options=transport,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=3,
        task_publish_retry_policy={
            "max_retries": 2,
            "interval_start": 0.2,
            "interval_step": 0.5,
            "interval_max": 1.0,
        },
        # Task events feed Flower (docker-compose.yml). Not on the filesystem broker: one host
        # has no Flower, and its fanout writes a file per event for any consumer that ever bound.
        worker_send_task_events=not settings.broker_url.startswith("filesystem"),
        task_send_sent_event=settings.task_sent_events
        and not settings.broker_url.startswith("filesystem"),
        worker_hijack_root_logger=False,
        timezone="UTC",
        beat_schedule={
            "reap": {"task": REAP, "schedule": timedelta(seconds=settings.reaper_interval_s)},
            "prune-artifacts": {
                "task": PRUNE_ARTIFACTS,
                "schedule": timedelta(seconds=PRUNE_INTERVAL_S),
            },
            **self_learning_schedule(settings),
        },
    )
    return app


def self_learning_schedule(settings: Settings) -> dict:
    """Start a cycle every interval (when on); close finished cycles as often as the reaper runs."""
    out: dict = {
        "self-learning-advance": {
            "task": SELF_LEARNING_ADVANCE,
            "schedule": timedelta(seconds=settings.reaper_interval_s),
        }
    }
    if settings.self_learning_interval_s:
        out["self-learning"] = {
            "task": SELF_LEARNING_START,
            "schedule": timedelta(seconds=settings.self_learning_interval_s),
        }
    return out


@lru_cache
def celery_app() -> Celery:
    return make_celery(get_settings())


def run_device(asked: RunDevice | None) -> RunDevice:
    """The device a new job's runs go to: the one asked, else COGRL_ROUTE_RUNS. A gpu job where
    no gpu queue is served is refused, naming the field: queued, it would wait for a worker that
    never comes, holding its key's quota of runs in flight (docs/decisions.md, "A gpu queue")."""
    settings = get_settings()
    device = asked or settings.route_runs
    if device == "gpu" and not settings.gpu_queue:
        raise InvalidField(
            ("device",),
            "no gpu queue is served here (COGRL_GPU_QUEUE is off): submit with device cpu, or "
            "start `cogrl worker --queue gpu` and set COGRL_GPU_QUEUE=true",
        )
    return device


def dispatch(run_id: str, to: str | None = None) -> bool:
    """Send one run to the workers on queue `to` (None: the job queue; its job's queue comes from
    app.jobs.service.send_runs); False when the broker cannot be reached (the run waits for the
    reaper)."""
    global _send_down_until
    if time.monotonic() < _send_down_until:
        return False
    try:
        celery_app().send_task(
            TRAIN_RUN, args=[run_id], queue=to or get_settings().queue, retry=True
        )
        return True
    except Exception as exc:  # kombu raises several families for an unreachable broker
        log.warning(
            "broker unreachable (%s); runs wait in the database for the reaper", type(exc).__name__
        )
        _send_down_until = time.monotonic() + _SEND_BACKOFF_S
        return False


def request_export(policy_id: str) -> bool:
    """Ask a worker to write the ONNX and TorchScript files of a policy made before exports
    existed (worker.export.convert_policy, idempotent). Sent at most once per _EXPORT_RESEND_S per
    policy and process, so clients polling for the file do not flood the queue."""
    global _send_down_until
    now = time.monotonic()
    if now < _send_down_until or now - _export_sent.get(policy_id, -1e9) < _EXPORT_RESEND_S:
        return False
    settings = get_settings()
    try:
        # Where the runs go by default: with COGRL_ROUTE_RUNS=gpu there may be no cpu worker.
        celery_app().send_task(
            EXPORT_POLICY,
            args=[policy_id],
            queue=settings.run_queue(settings.route_runs),
            retry=True,
        )
    except Exception as exc:
        log.warning(
            "broker unreachable (%s); export of policy %s not requested",
            type(exc).__name__,
            policy_id,
        )
        _send_down_until = now + _SEND_BACKOFF_S
        return False
    if len(_export_sent) > 10_000:
        _export_sent.clear()
    _export_sent[policy_id] = now
    return True


def broker_reachable() -> bool:
    try:
        with celery_app().connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
        return True
    except Exception:
        return False


# --- what the broker still holds ---------------------------------------------------------


@dataclass
class Held:
    """Run ids with a message in the broker: waiting in the queue, or delivered and not yet acked."""

    ready: set[str] = field(default_factory=set)
    unacked_since: dict[str, float] = field(
        default_factory=dict
    )  # run id -> epoch seconds of delivery


def _run_id_of(payload: dict[str, Any]) -> str | None:
    """The run id inside a kombu message for cogrl.train_run (Celery protocol 2: args in the body)."""
    if (payload.get("headers") or {}).get("task") != TRAIN_RUN:
        return None
    try:
        body = payload["body"]
        if payload.get("properties", {}).get("body_encoding") == "base64":
            body = base64.b64decode(body)
        args = json.loads(body)[0]
        return str(args[0])
    except (KeyError, IndexError, TypeError, ValueError):
        return None


def held_runs() -> Held | None:
    """What the broker holds for our run queues (the job queue and the gpu queue); None for a
    broker we cannot look into."""
    settings = get_settings()
    url = settings.broker_url
    held = Held()
    if url.startswith("filesystem"):
        for name in settings.run_queues:
            for path in (settings.broker_dir / "queue").glob(f"*.{name}.msg"):
                try:
                    run_id = _run_id_of(json.loads(path.read_bytes()))
                except (OSError, ValueError):
                    continue  # read and deleted by a worker between the listing and now
                if run_id:
                    held.ready.add(run_id)
        return held
    if not url.startswith(("redis://", "rediss://")):
        return None
    import redis
    from kombu.transport.redis import Channel

    client = redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=5)
    for name in settings.run_queues:
        for key in _redis_keys(name):
            for raw in client.lrange(key, 0, -1):
                run_id = _run_id_of(json.loads(raw))
                if run_id:
                    held.ready.add(run_id)
    # redis-py's annotations cover every client; this one (no decode_responses) answers bytes.
    scored = cast(
        list[tuple[bytes, float]],
        client.zrange(Channel.unacked_index_key, 0, -1, withscores=True),
    )
    since = {tag.decode(): score for tag, score in scored}
    unacked = cast(dict[bytes, bytes], client.hgetall(Channel.unacked_key))
    for tag, raw in unacked.items():
        payload = json.loads(raw)[0]
        run_id = _run_id_of(payload)
        if run_id:
            held.unacked_since[run_id] = since.get(tag.decode(), 0.0)
    return held


def _redis_keys(queue: str) -> list[str]:
    """kombu keeps a Redis queue as a list per priority step: the queue's name, then the name,
    the separator and the step."""
    from kombu.transport.redis import PRIORITY_STEPS, Channel

    return [queue if not pri else f"{queue}{Channel.sep}{pri}" for pri in PRIORITY_STEPS]


# --- how much is waiting (GET /metrics) --------------------------------------------------


@lru_cache
def _redis_client(url: str) -> Any:
    import redis

    return redis.Redis.from_url(url, socket_connect_timeout=2, socket_timeout=2)


def queue_depths() -> dict[str, int] | None:
    """Messages waiting in the broker, not yet delivered to a worker, for the queues runs are
    sent to (COGRL_QUEUE and its gpu queue) and the housekeeping one; None for a broker we cannot
    look into.

    On Redis the depth is the sum of the lengths of a queue's lists (_redis_keys), read in one
    round trip.
    Messages a worker holds unacked are not counted: kombu keeps them in one hash for every queue.
    On the embedded filesystem broker a message is a file `<stamp>_<uuid>.<queue>.msg` in the
    queue folder until a worker reads it (and deletes it), so the depth is the count of files.
    """
    settings = get_settings()
    names = (*settings.run_queues, settings.housekeeping_queue)
    url = settings.broker_url
    if url.startswith("filesystem"):
        folder = settings.broker_dir / "queue"
        if not folder.is_dir():
            return dict.fromkeys(names, 0)
        files = [p.name for p in folder.iterdir()]
        return {name: sum(f.endswith(f".{name}.msg") for f in files) for name in names}
    if not url.startswith(("redis://", "rediss://")):
        return None
    pipe = _redis_client(url).pipeline(transaction=False)
    keys = {name: _redis_keys(name) for name in names}
    for name in names:
        for key in keys[name]:
            pipe.llen(key)
    lengths = iter(cast(list[int], pipe.execute()))
    return {name: sum(next(lengths) for _ in keys[name]) for name in names}
