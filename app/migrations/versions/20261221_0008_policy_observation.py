"""policy observation version: which observation layout a policy was trained on

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-21 17:40:00

The observation gained the slot the team's matching assigns (sim.observation.VERSION 2, two more
vector fields), so the weights of earlier policies no longer fit it. Rows from before this
revision saw version 1; the API refuses to act with them or start a run from them, and says why.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("observation", sa.Integer(), server_default=sa.text("1"), nullable=False)
        )


def downgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("observation")
