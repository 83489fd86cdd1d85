"""artifact store: an artifact's bytes in an object store, its key in the row

Revision ID: 0014
Revises: 0013
Create Date: 2026-12-24 07:00:00

Artifacts were `bytea` rows (`artifacts.content`): a download loaded the whole value into memory,
a checkpoint was rewritten in place, and the database grew with every run. Their bytes now go to
an object store (app/artifacts/store.py: a folder, or an S3-compatible bucket) under `key`, and
the row keeps the key, size, sha256 and kind. `content` stays, nullable, for rows written before:
they are read as they are until `cogrl artifacts migrate` moves them into the store.

Downgrading needs every artifact's bytes back in `content` first (`cogrl artifacts migrate
--reverse`); it refuses while a row has only a key.
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0014"
down_revision = "0013"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("artifacts", schema=None) as batch_op:
        batch_op.add_column(sa.Column("key", sa.String(length=255), nullable=True))
        batch_op.alter_column("content", existing_type=sa.LargeBinary(), nullable=True)
        batch_op.create_index("ix_artifacts_key", ["key"], unique=True)


def downgrade() -> None:
    stored = op.get_bind().scalar(sa.text("SELECT count(*) FROM artifacts WHERE content IS NULL"))
    if stored:
        raise RuntimeError(
            f"{stored} artifact(s) keep their bytes only in the artifact store: run "
            "`cogrl artifacts migrate --reverse` before downgrading below 0013"
        )
    with op.batch_alter_table("artifacts", schema=None) as batch_op:
        batch_op.drop_index("ix_artifacts_key")
        batch_op.alter_column("content", existing_type=sa.LargeBinary(), nullable=False)
        batch_op.drop_column("key")
