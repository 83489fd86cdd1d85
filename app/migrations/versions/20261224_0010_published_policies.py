"""published policies: which weights every key may read and start from

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-24 10:00:00

A warm start (named or chosen by `auto`) could start from any case's incumbent policy, another
key's included, and a run with no update, or a recalled one, handed that policy's bytes back as
the caller's own. A policy is now its owner's unless it is published: by an admin, or
at birth when the service's own job (seeding, self-learning) made it from published weights or
none. NULL `published_at`: private. The service's policies made before this revision are
published by the same rule, applied until nothing changes (a chain of warm starts is published
link by link, from its cold root); every other policy stays private.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None

# The rule of app.policies.service.born_published, in SQL: a policy of the service's own job
# (no owner; seeding or self-learning) that started from random weights (no warm start in its
# selection) or from a published policy. A start deleted since (the key SET NULL, the selection
# still naming it) has a lineage no one can tell: private.
_NO_WARM_START = {
    "postgresql": "jsonb_typeof(j.selection::jsonb -> 'warm_start') IS DISTINCT FROM 'object'",
    "sqlite": "json_extract(j.selection, '$.warm_start') IS NULL",
}
_PUBLISH_SERVICE_POLICIES = """
    UPDATE policies SET published_at = CURRENT_TIMESTAMP, published_by = 'service'
    WHERE published_at IS NULL AND job_id IN (
        SELECT j.id FROM jobs j
        WHERE j.owner IS NULL AND j.purpose IN ('seed', 'self_learning') AND (
            (j.warm_start_policy_id IS NULL AND {no_warm_start}) OR j.warm_start_policy_id IN (
                SELECT s.id FROM policies s WHERE s.published_at IS NOT NULL
            )
        )
    )
"""


def upgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("published_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.add_column(sa.Column("published_by", sa.String(length=64), nullable=True))
    bind = op.get_bind()
    publish = sa.text(
        _PUBLISH_SERVICE_POLICIES.format(no_warm_start=_NO_WARM_START[bind.dialect.name])
    )
    while bind.execute(publish).rowcount:
        pass  # each pass publishes the next link of the service's warm-start chains


def downgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_column("published_by")
        batch_op.drop_column("published_at")
