"""`celery -A worker.celery_app worker|beat`: the shared Celery app with our tasks registered."""

from __future__ import annotations

import logging

from celery.signals import worker_init, worker_process_init, worker_shutting_down

from app.queue import celery_app
from app.settings import get_settings

app = celery_app()
log = logging.getLogger("cogrl.worker")


@worker_init.connect
def _check_device(sender: object = None, **_: object) -> None:
    # A worker on a run queue whose COGRL_DEVICE this machine lacks does not start: each run it
    # took would fail on every attempt. (Beat's worker, on the housekeeping queue, trains
    # nothing.) Counting GPUs goes through NVML and leaves CUDA uninitialised before the pool
    # forks (learn.common.resolve_device). SystemExit, not an exception: Celery logs a signal
    # handler's exceptions and carries on.
    from learn.common import InvalidDevice, resolve_device

    consumed = getattr(getattr(sender, "app", app).amqp.queues, "consume_from", None)
    settings = get_settings()
    if consumed and not set(consumed) & set(settings.run_queues):  # None: the default, a run queue
        return
    try:
        resolve_device(settings.device)
    except InvalidDevice as exc:
        log.critical("COGRL_DEVICE=%s: %s; the worker does not start", settings.device, exc)
        raise SystemExit(f"COGRL_DEVICE={settings.device}: {exc}") from exc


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
