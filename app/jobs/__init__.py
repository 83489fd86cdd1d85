"""Jobs: submission (service.py, with quotas and idempotent replays), the run state machine the
database owns (runs.py), and their routes, schemas and queries."""
