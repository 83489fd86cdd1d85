"""cognition: self-learning cycles and candidates, curation audit trail, library state, case lower bounds and result provenance

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13 09:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None

JSON = sa.JSON().with_variant(postgresql.JSONB(), "postgresql")
RUNNING = sa.text("status = 'running'")


def upgrade() -> None:
    with op.batch_alter_table('cases', schema=None) as batch_op:
        batch_op.add_column(sa.Column('score_lower', sa.Float(), nullable=False, server_default='0'))
        batch_op.add_column(sa.Column('revisited_at', sa.DateTime(timezone=True), nullable=True))
    # Existing cases: the lower bound of a single restart under the prior (evaluation.PRIOR_STD).
    op.execute("UPDATE cases SET score_lower = score - 0.25")
    with op.batch_alter_table('cases', schema=None) as batch_op:
        batch_op.alter_column('score_lower', server_default=None)

    with op.batch_alter_table('case_results', schema=None) as batch_op:
        batch_op.add_column(sa.Column('provenance', JSON, nullable=False, server_default='{}'))
    with op.batch_alter_table('case_results', schema=None) as batch_op:
        batch_op.alter_column('provenance', server_default=None)

    op.create_table('case_events',
    sa.Column('id', sa.String(length=32), nullable=False),
    sa.Column('case_id', sa.String(length=32), nullable=False),
    sa.Column('action', sa.String(length=16), nullable=False),
    sa.Column('actor', sa.String(length=64), nullable=False),
    sa.Column('reason', sa.Text(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['case_id'], ['cases.id'], name=op.f('fk_case_events_case_id_cases'), ondelete='CASCADE'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_case_events'))
    )
    with op.batch_alter_table('case_events', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_case_events_case_id'), ['case_id'], unique=False)

    op.create_table('library_state',
    sa.Column('id', sa.Integer(), nullable=False),
    sa.Column('version', sa.Integer(), nullable=False),
    sa.Column('token', sa.String(length=32), nullable=False),
    sa.Column('changed_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_library_state'))
    )
    op.execute("INSERT INTO library_state (id, version, token, changed_at) VALUES (1, 0, 'initial', CURRENT_TIMESTAMP)")

    op.create_table('cycles',
    sa.Column('id', sa.String(length=32), nullable=False),
    sa.Column('status', sa.String(length=16), nullable=False),
    sa.Column('trigger', sa.String(length=16), nullable=False),
    sa.Column('actor', sa.String(length=64), nullable=False),
    sa.Column('plan', JSON, nullable=False),
    sa.Column('budget_env_steps', sa.Integer(), nullable=False),
    sa.Column('spent_env_steps', sa.Integer(), nullable=False),
    sa.Column('sampled', JSON, nullable=False),
    sa.Column('kept', JSON, nullable=False),
    sa.Column('summary', JSON, nullable=False),
    sa.Column('error', sa.Text(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_cycles'))
    )
    with op.batch_alter_table('cycles', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_cycles_created_at'), ['created_at'], unique=False)
        batch_op.create_index('uq_cycles_running', ['status'], unique=True,
                              postgresql_where=RUNNING, sqlite_where=RUNNING)

    op.create_table('cycle_candidates',
    sa.Column('id', sa.String(length=32), nullable=False),
    sa.Column('cycle_id', sa.String(length=32), nullable=False),
    sa.Column('position', sa.Integer(), nullable=False),
    sa.Column('case_id', sa.String(length=32), nullable=False),
    sa.Column('job_id', sa.String(length=32), nullable=True),
    sa.Column('source', sa.String(length=16), nullable=False),
    sa.Column('algorithm', sa.String(length=32), nullable=False),
    sa.Column('hyperparameters', JSON, nullable=False),
    sa.Column('why', sa.Text(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['case_id'], ['cases.id'], name=op.f('fk_cycle_candidates_case_id_cases'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['cycle_id'], ['cycles.id'], name=op.f('fk_cycle_candidates_cycle_id_cycles'), ondelete='CASCADE'),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], name=op.f('fk_cycle_candidates_job_id_jobs'), ondelete='SET NULL'),
    sa.PrimaryKeyConstraint('id', name=op.f('pk_cycle_candidates')),
    sa.UniqueConstraint('job_id', name=op.f('uq_cycle_candidates_job_id'))
    )
    with op.batch_alter_table('cycle_candidates', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_cycle_candidates_case_id'), ['case_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_cycle_candidates_cycle_id'), ['cycle_id'], unique=False)


def downgrade() -> None:
    with op.batch_alter_table('cycle_candidates', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_cycle_candidates_cycle_id'))
        batch_op.drop_index(batch_op.f('ix_cycle_candidates_case_id'))
    op.drop_table('cycle_candidates')
    with op.batch_alter_table('cycles', schema=None) as batch_op:
        batch_op.drop_index('uq_cycles_running', postgresql_where=RUNNING, sqlite_where=RUNNING)
        batch_op.drop_index(batch_op.f('ix_cycles_created_at'))
    op.drop_table('cycles')
    op.drop_table('library_state')
    with op.batch_alter_table('case_events', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_case_events_case_id'))
    op.drop_table('case_events')
    with op.batch_alter_table('case_results', schema=None) as batch_op:
        batch_op.drop_column('provenance')
    with op.batch_alter_table('cases', schema=None) as batch_op:
        batch_op.drop_column('revisited_at')
        batch_op.drop_column('score_lower')
