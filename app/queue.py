"""The Celery application both sides share: the API sends run ids, workers execute them.

Celery only carries ids; the database owns every state. Settings follow Celery's reliability
advice (REFERENCES.md): late acks, requeue on a lost worker, prefetch 1, and a visibility
timeout longer than the longest job.
"""

from __future__ import annotations

from datetime import timedelta
from functools import lru_cache

from celery import Celery

from app.settings import Settings, get_settings

TRAIN_RUN = "cogrl.train_run"
REAP = "cogrl.reap"
SELF_LEARNING_START = "cogrl.self_learning_start"
SELF_LEARNING_ADVANCE = "cogrl.self_learning_advance"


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
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_ignore_result=True,
        worker_prefetch_multiplier=1,
        task_time_limit=settings.job_time_limit_s + 300,
        task_soft_time_limit=settings.job_time_limit_s,
        broker_transport_options=transport,
        broker_connection_retry_on_startup=True,
        broker_connection_timeout=3,
        task_publish_retry_policy={"max_retries": 2, "interval_start": 0.2, "interval_step": 0.5, "interval_max": 1.0},
        worker_send_task_events=False,
        worker_hijack_root_logger=False,
        timezone="UTC",
        beat_schedule={
            "reap": {"task": REAP, "schedule": timedelta(seconds=settings.reaper_interval_s)},
            **self_learning_schedule(settings),
        },
    )
    return app


def self_learning_schedule(settings: Settings) -> dict:
    """Start a cycle every interval (when on); close finished cycles as often as the reaper runs."""
    out: dict = {"self-learning-advance": {"task": SELF_LEARNING_ADVANCE,
                                           "schedule": timedelta(seconds=settings.reaper_interval_s)}}
    if settings.self_learning_interval_s:
        out["self-learning"] = {"task": SELF_LEARNING_START,
                                "schedule": timedelta(seconds=settings.self_learning_interval_s)}
    return out


@lru_cache
def celery_app() -> Celery:
    return make_celery(get_settings())


def dispatch(run_id: str) -> None:
    """Send one run to the workers. Raises when the broker cannot be reached."""
    celery_app().send_task(TRAIN_RUN, args=[run_id], queue=get_settings().queue, retry=True)


def broker_reachable() -> bool:
    try:
        with celery_app().connection_for_write() as conn:
            conn.ensure_connection(max_retries=1, timeout=2)
        return True
    except Exception:
        return False
