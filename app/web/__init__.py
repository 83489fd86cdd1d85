"""The dashboard: server-rendered pages over the same service code the API uses (app/web/pages.py)."""
