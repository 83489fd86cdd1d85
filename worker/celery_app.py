"""`celery -A worker.celery_app worker|beat`: the shared Celery app with our tasks registered."""

from __future__ import annotations

from celery.signals import worker_process_init

from app.queue import celery_app
from app.settings import get_settings

app = celery_app()


@worker_process_init.connect
def _limit_threads(**_: object) -> None:
    # Each pool process gets its share of the cores; torch's default would oversubscribe them.
    import torch

    settings = get_settings()
    torch.set_num_threads(max(1, settings.cores() // max(1, settings.worker_concurrency)))


import worker.tasks  # noqa: E402,F401  (registers the tasks on `app`)
