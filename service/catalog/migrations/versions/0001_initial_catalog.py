"""initial catalog

Revision ID: 0001
Revises: (none)
"""

import sqlalchemy as sa
from alembic import op

revision = '0001'
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table('aircraft_configs',
    sa.Column('sha256', sa.String(length=64), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('text', sa.Text(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('sha256')
    )
    op.create_table('nightly_runs',
    sa.Column('night', sa.String(length=10), nullable=False),
    sa.Column('trigger', sa.String(length=20), nullable=False),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('jobs', sa.Integer(), nullable=False),
    sa.Column('removed_results', sa.Integer(), nullable=False),
    sa.PrimaryKeyConstraint('night')
    )
    op.create_table('soundings',
    sa.Column('id', sa.String(length=80), nullable=False),
    sa.Column('file_sha256', sa.String(length=64), nullable=False),
    sa.Column('storage_key', sa.String(length=500), nullable=False),
    sa.Column('index_in_file', sa.Integer(), nullable=False),
    sa.Column('station_id', sa.String(length=40), nullable=True),
    sa.Column('station_name', sa.String(length=200), nullable=True),
    sa.Column('lat_deg', sa.Float(), nullable=True),
    sa.Column('lon_deg', sa.Float(), nullable=True),
    sa.Column('launch_time', sa.DateTime(timezone=True), nullable=True),
    sa.Column('source_format', sa.String(length=40), nullable=False),
    sa.Column('levels', sa.Integer(), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('soundings', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_soundings_file_sha256'), ['file_sha256'], unique=False)
        batch_op.create_index(batch_op.f('ix_soundings_launch_time'), ['launch_time'], unique=False)

    op.create_table('tokens',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('token_sha256', sa.String(length=64), nullable=False),
    sa.Column('role', sa.String(length=12), nullable=False),
    sa.Column('name', sa.String(length=200), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('revoked_at', sa.DateTime(timezone=True), nullable=True),
    sa.PrimaryKeyConstraint('id'),
    sa.UniqueConstraint('token_sha256')
    )
    op.create_table('dumps',
    sa.Column('id', sa.String(length=64), nullable=False),
    sa.Column('filename', sa.String(length=255), nullable=False),
    sa.Column('size_bytes', sa.BigInteger(), nullable=False),
    sa.Column('storage_key', sa.String(length=500), nullable=False),
    sa.Column('aircraft_sha256', sa.String(length=64), nullable=True),
    sa.Column('uploaded_by', sa.Integer(), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['aircraft_sha256'], ['aircraft_configs.sha256'], ),
    sa.PrimaryKeyConstraint('id')
    )
    op.create_table('flights',
    sa.Column('id', sa.String(length=40), nullable=False),
    sa.Column('dump_id', sa.String(length=64), nullable=False),
    sa.Column('aircraft', sa.String(length=200), nullable=False),
    sa.Column('utc_start', sa.DateTime(timezone=True), nullable=False),
    sa.Column('utc_end', sa.DateTime(timezone=True), nullable=False),
    sa.Column('lat_deg', sa.Float(), nullable=True),
    sa.Column('lon_deg', sa.Float(), nullable=True),
    sa.Column('result_id', sa.Integer(), nullable=True),
    sa.Column('updated_at', sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(['dump_id'], ['dumps.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('flights', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_flights_dump_id'), ['dump_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_flights_utc_start'), ['utc_start'], unique=False)

    op.create_table('jobs',
    sa.Column('id', sa.String(length=32), nullable=False),
    sa.Column('dump_id', sa.String(length=64), nullable=False),
    sa.Column('kind', sa.String(length=20), nullable=False),
    sa.Column('state', sa.String(length=12), nullable=False),
    sa.Column('progress', sa.Float(), nullable=False),
    sa.Column('stage', sa.String(length=100), nullable=True),
    sa.Column('attempts', sa.Integer(), nullable=False),
    sa.Column('processing_version', sa.String(length=40), nullable=False),
    sa.Column('config_hash', sa.String(length=64), nullable=False),
    sa.Column('job_key', sa.String(length=200), nullable=False),
    sa.Column('force', sa.Integer(), nullable=False),
    sa.Column('error', sa.JSON(), nullable=True),
    sa.Column('flights', sa.JSON(), nullable=True),
    sa.Column('worker', sa.String(length=200), nullable=True),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('enqueued_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('started_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('heartbeat_at', sa.DateTime(timezone=True), nullable=True),
    sa.Column('finished_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['dump_id'], ['dumps.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_jobs_dump_id'), ['dump_id'], unique=False)
        batch_op.create_index(batch_op.f('ix_jobs_job_key'), ['job_key'], unique=False)
        batch_op.create_index(batch_op.f('ix_jobs_state'), ['state'], unique=False)

    op.create_table('results',
    sa.Column('id', sa.Integer(), autoincrement=True, nullable=False),
    sa.Column('flight_id', sa.String(length=40), nullable=False),
    sa.Column('job_id', sa.String(length=32), nullable=False),
    sa.Column('dump_id', sa.String(length=64), nullable=False),
    sa.Column('processing_version', sa.String(length=40), nullable=False),
    sa.Column('config_hash', sa.String(length=64), nullable=False),
    sa.Column('storage_key', sa.String(length=500), nullable=False),
    sa.Column('products', sa.JSON(), nullable=False),
    sa.Column('documents', sa.JSON(), nullable=False),
    sa.Column('state', sa.String(length=12), nullable=False),
    sa.Column('created_at', sa.DateTime(timezone=True), nullable=False),
    sa.Column('superseded_at', sa.DateTime(timezone=True), nullable=True),
    sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], ),
    sa.PrimaryKeyConstraint('id')
    )
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.create_index(batch_op.f('ix_results_flight_id'), ['flight_id'], unique=False)
        batch_op.create_index('ix_results_flight_job', ['flight_id', 'job_id'], unique=True)

    op.create_table('sounding_matches',
    sa.Column('sounding_id', sa.String(length=80), nullable=False),
    sa.Column('flight_id', sa.String(length=40), nullable=False),
    sa.Column('distance_km', sa.Float(), nullable=True),
    sa.Column('hours_apart', sa.Float(), nullable=False),
    sa.ForeignKeyConstraint(['flight_id'], ['flights.id'], ),
    sa.ForeignKeyConstraint(['sounding_id'], ['soundings.id'], ),
    sa.PrimaryKeyConstraint('sounding_id', 'flight_id')
    )


def downgrade() -> None:
    op.drop_table('sounding_matches')
    with op.batch_alter_table('results', schema=None) as batch_op:
        batch_op.drop_index('ix_results_flight_job')
        batch_op.drop_index(batch_op.f('ix_results_flight_id'))

    op.drop_table('results')
    with op.batch_alter_table('jobs', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_jobs_state'))
        batch_op.drop_index(batch_op.f('ix_jobs_job_key'))
        batch_op.drop_index(batch_op.f('ix_jobs_dump_id'))

    op.drop_table('jobs')
    with op.batch_alter_table('flights', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_flights_utc_start'))
        batch_op.drop_index(batch_op.f('ix_flights_dump_id'))

    op.drop_table('flights')
    op.drop_table('dumps')
    op.drop_table('tokens')
    with op.batch_alter_table('soundings', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_soundings_launch_time'))
        batch_op.drop_index(batch_op.f('ix_soundings_file_sha256'))

    op.drop_table('soundings')
    op.drop_table('nightly_runs')
    op.drop_table('aircraft_configs')
