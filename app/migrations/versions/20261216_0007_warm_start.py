"""warm start: the policy a job's runs start from

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-16 16:00:00

Warm starts between cases: a job may fine-tune a neighbouring case's best policy
instead of training from random weights. The column is the lineage the dashboard draws; it is
set to NULL if that policy's job is ever deleted, and the job's `selection.warm_start` keeps the
ids as text.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("warm_start_policy_id", sa.String(length=32), nullable=True))
        batch_op.create_index(
            batch_op.f("ix_jobs_warm_start_policy_id"), ["warm_start_policy_id"], unique=False
        )
        batch_op.create_foreign_key(
            batch_op.f("fk_jobs_warm_start_policy_id_policies"),
            "policies",
            ["warm_start_policy_id"],
            ["id"],
            ondelete="SET NULL",
        )


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_constraint(
            batch_op.f("fk_jobs_warm_start_policy_id_policies"), type_="foreignkey"
        )
        batch_op.drop_index(batch_op.f("ix_jobs_warm_start_policy_id"))
        batch_op.drop_column("warm_start_policy_id")
