"""Celery workers: the tasks (train, reap) and the learning algorithms they run."""
