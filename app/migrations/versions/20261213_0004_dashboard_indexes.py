"""dashboard indexes: a run's artifacts by run id, the case library by last improvement

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-13 02:00:00

The job and case pages look up a policy's picture, episode and attention by run id (one lookup
per page, but a scan of every artifact without the index); the case library's default order is
"last improved first".
"""

from __future__ import annotations

from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index(op.f("ix_artifacts_run_id"), "artifacts", ["run_id"])
    op.create_index(op.f("ix_cases_improved_at"), "cases", ["improved_at"])


def downgrade() -> None:
    op.drop_index(op.f("ix_cases_improved_at"), table_name="cases")
    op.drop_index(op.f("ix_artifacts_run_id"), table_name="artifacts")
