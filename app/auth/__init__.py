"""Who is asking: API keys and their scopes, dashboard sessions, open mode on loopback, and the
rate limits (service.py holds the FastAPI dependencies; routes.py the session endpoints)."""
