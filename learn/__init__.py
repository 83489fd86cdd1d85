"""The learning code: each algorithm's hyperparameters (`learn/<algorithm>/params.py`, torch-free)
beside its trainer (`trainer.py`), the shared networks, replay and training loop, and one
training interface over all of them (`learn.training`). It imports `sim` alone: never `app` or
`worker` (docs/architecture.md). This module imports no torch, so `learn.registry` stays light.
"""
