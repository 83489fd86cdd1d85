"""policy registry: a policy's name, its version under that name, and its tags

Revision ID: 0013
Revises: 0012
Create Date: 2026-12-24 06:50:00

Policies had only an id. Each now has a `name` (by default its scenario's short name in the
presets' manner: "formation-5", "containment-12-3lm", "formation-5-6m") and a `version` that
counts up per name in the order policies got it; (name, version) is unique. `policy_names` holds
each name's last version, the counter a new policy (or a renamed one) takes its version from
under that row's lock, so two at once never take the same. `policy_tags` holds a policy's tags,
one row each. Existing policies are named from their scenario and numbered by `created_at`
(then id) within each name, and the counters start where the numbering ends.
"""

from __future__ import annotations

import json
from typing import Any

import sqlalchemy as sa
from alembic import op

revision = "0013"
down_revision = "0012"
branch_labels = None
depends_on = None

# The presets' landmarks per task, and the rule of sim.spec.short_name as it stands at this
# revision (a migration keeps its own copy, so a later change of the rule changes no history).
_PRESET_LANDMARKS = {"formation": 1, "containment": 2}


def _short_name(body: dict[str, Any]) -> str:
    kind, n = body.get("kind", "formation"), body.get("n_agents", 5)
    name = f"{kind}-{n}"
    landmarks = body.get("n_landmarks", _PRESET_LANDMARKS.get(kind))
    if landmarks != _PRESET_LANDMARKS.get(kind):
        name += f"-{landmarks}lm"
    map_size = body.get("map_size", 3.0)
    if map_size != 3.0:
        name += f"-{map_size:g}m"
    return name


def upgrade() -> None:
    op.create_table(
        "policy_names",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("versions", sa.Integer(), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_policy_names")),
    )
    op.create_table(
        "policy_tags",
        sa.Column("policy_id", sa.String(length=32), nullable=False),
        sa.Column("tag", sa.String(length=32), nullable=False),
        sa.ForeignKeyConstraint(
            ["policy_id"],
            ["policies.id"],
            name=op.f("fk_policy_tags_policy_id_policies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("policy_id", "tag", name=op.f("pk_policy_tags")),
    )
    with op.batch_alter_table("policy_tags", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_policy_tags_tag"), ["tag"], unique=False)
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("name", sa.String(length=64), nullable=True))
        batch_op.add_column(sa.Column("version", sa.Integer(), nullable=True))

    bind = op.get_bind()
    rows = bind.execute(
        sa.text(
            "SELECT p.id, s.body FROM policies p JOIN specs s ON s.id = p.spec_id "
            "ORDER BY p.created_at, p.id"
        )
    ).all()
    versions: dict[str, int] = {}
    named = []
    for policy_id, body in rows:
        name = _short_name(json.loads(body) if isinstance(body, str) else body)
        versions[name] = versions.get(name, 0) + 1
        named.append({"id": policy_id, "name": name, "version": versions[name]})
    if named:
        bind.execute(
            sa.text("UPDATE policies SET name = :name, version = :version WHERE id = :id"), named
        )
        bind.execute(
            sa.text("INSERT INTO policy_names (name, versions) VALUES (:name, :versions)"),
            [{"name": n, "versions": v} for n, v in versions.items()],
        )

    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.alter_column("name", existing_type=sa.String(length=64), nullable=False)
        batch_op.alter_column("version", existing_type=sa.Integer(), nullable=False)
        batch_op.create_unique_constraint(batch_op.f("uq_policies_name"), ["name", "version"])
        batch_op.create_index(batch_op.f("ix_policies_created_at"), ["created_at"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("policies", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_policies_created_at"))
        batch_op.drop_constraint(batch_op.f("uq_policies_name"), type_="unique")
        batch_op.drop_column("version")
        batch_op.drop_column("name")
    with op.batch_alter_table("policy_tags", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_policy_tags_tag"))
    op.drop_table("policy_tags")
    op.drop_table("policy_names")
