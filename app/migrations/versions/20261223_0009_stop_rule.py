"""stop rule: a job's target and the env steps its schedules run over

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-23 21:10:00

A job's budget became a cap that the library may propose (app/library/budgets.py): its runs
stop once the target is confirmed or on a plateau. `budget_env_steps` stays the cap;
`schedule_env_steps` is what epsilon and learning-rate decay run over (NULL: the cap, as every
job before this revision); `target` is the stop rule (NULL: train to the cap).
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = "0009"
down_revision = "0008"
branch_labels = None
depends_on = None

JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("schedule_env_steps", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("target", JSON, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("target")
        batch_op.drop_column("schedule_env_steps")
