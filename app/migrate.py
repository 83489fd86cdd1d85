"""Bringing a database to the code's schema: alembic upgrade head, then the algorithm registry
mirrored into its table. Beside app.db rather than in it: the mirror needs the models, which need
app.db."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config

from app.db import engine_for
from app.library.registry_sync import sync_algorithms
from app.settings import get_settings

# Inside the package (its package data), not beside the checkout: an installed wheel migrates
# too. The checkout's alembic.ini, for the alembic command line, points here as well.
SCRIPTS = Path(__file__).resolve().parent / "migrations"


def alembic_config(url: str | None = None) -> Config:
    """Alembic's configuration for the package's migrations, on `url` (else the settings')."""
    cfg = Config()
    cfg.set_main_option("script_location", str(SCRIPTS))
    cfg.set_main_option("path_separator", "os")
    if url:
        cfg.attributes["url"] = url
    return cfg


def migrate_database(url: str | None = None) -> None:
    """alembic upgrade head, then mirror the algorithm registry into its table."""
    command.upgrade(alembic_config(url), "head")
    sync_algorithms(engine_for(url or get_settings().database_url))
