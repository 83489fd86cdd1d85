"""library changes: which cases each library version touched

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-16 13:30:00

One row per `library_state.version`, so that a matcher updates its matrix from the changed rows
instead of reloading every case (app.library.matcher). The current version gets a row without
case ids: a matcher that loaded it can go on from there incrementally.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None

JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    op.create_table(
        "library_changes",
        sa.Column("version", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("token", sa.String(length=32), nullable=False),
        sa.Column("case_ids", JSON, nullable=True),
        sa.Column("changed_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("version", name=op.f("pk_library_changes")),
    )
    op.execute(
        "INSERT INTO library_changes (version, token, case_ids, changed_at) "
        "SELECT version, token, NULL, changed_at FROM library_state WHERE id = 1"
    )


def downgrade() -> None:
    op.drop_table("library_changes")
