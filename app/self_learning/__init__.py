"""Offline self-learning: cycles that re-test and improve the library's cases on a schedule,
their pruning, and their routes."""
