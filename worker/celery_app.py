"""`celery -A worker.celery_app worker|beat`: the shared Celery app with our tasks registered."""

from __future__ import annotations

from celery.signals import worker_process_init, worker_shutting_down

from app.queue import celery_app
from app.settings import get_settings

app = celery_app()


@worker_process_init.connect
def _limit_threads(**_: object) -> None:
    # Each pool process gets its share of the cores; torch's default would oversubscribe them.
    import torch

    settings = get_settings()
    torch.set_num_threads(max(1, settings.cores() // max(1, settings.worker_concurrency)))


@worker_shutting_down.connect
def _drain(**_: object) -> None:
    # SIGTERM (a deploy): running restarts stop at their next progress report and go back to the
    # queue, to resume from their last checkpoint elsewhere, instead of holding the shutdown for hours.
    from worker.runner import DRAINING

    DRAINING.value = 1


import worker.tasks  # noqa: E402,F401  (registers the tasks on `app`)
