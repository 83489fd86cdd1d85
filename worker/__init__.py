"""The outermost layer: the Celery app and its tasks (train, evaluate, export, self-learn,
housekeeping) and the `cogrl` command line, calling app's services and the learning code."""
