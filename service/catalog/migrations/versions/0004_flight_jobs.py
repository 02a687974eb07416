"""a dump's job fans out into one child job per flight (parent_id, flight_id)

Existing jobs are dumps' jobs (no parent); their state values stay valid.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('jobs') as b:
        b.add_column(sa.Column('parent_id', sa.String(32), nullable=True))
        b.add_column(sa.Column('flight_id', sa.String(120), nullable=True))
        b.create_index('ix_jobs_parent_id', ['parent_id'])


def downgrade() -> None:
    with op.batch_alter_table('jobs') as b:
        b.drop_index('ix_jobs_parent_id')
        b.drop_column('flight_id')
        b.drop_column('parent_id')
