"""job device: which queue a job's runs go to

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-24 06:30:00

GPU workers consume a queue of their own (`<COGRL_QUEUE>-gpu`). A job's `device` ("cpu" or
"gpu") says which queue its runs are sent to; it is fixed when the job is made, so a requeue and
the reaper's resends go where the first send went. Every job before this revision ran on the job
queue: "cpu".
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("device", sa.String(length=8), nullable=False, server_default="cpu")
        )


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("device")
