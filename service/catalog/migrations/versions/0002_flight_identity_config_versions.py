"""flight identity by aircraft, start and dump; configuration versions; unique job keys

Existing flights get the key of ``service.identity.flight_key`` (their old id, the chain's
start second, is kept as ``source_flight_id``); their results and sounding matches follow.
Results of dumps whose flight another dump had taken over are re-pointed at that dump's
own key; such a dump has no flight row, so the next nightly run reprocesses it and its
flight is back. Every dump gets configuration version 1 (the one it has now). Duplicate job
keys of earlier versions are made distinct before the key becomes unique.

Revision ID: 0002
Revises: 0001
"""

import datetime as dt

import sqlalchemy as sa
from alembic import op

from service.identity import flight_key

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def _dumps_and_configs() -> None:
    with op.batch_alter_table('dumps') as b:
        b.add_column(sa.Column('config_version', sa.Integer(), nullable=False,
                               server_default='1'))
        b.add_column(sa.Column('state', sa.String(12), nullable=False,
                               server_default='accepted'))
        b.add_column(sa.Column('rejected', sa.JSON(), nullable=True))
        b.create_index('ix_dumps_state', ['state'])
    op.create_table(
        'dump_configs',
        sa.Column('dump_id', sa.String(64), sa.ForeignKey('dumps.id'), primary_key=True),
        sa.Column('version', sa.Integer(), primary_key=True),
        sa.Column('aircraft_sha256', sa.String(64), sa.ForeignKey('aircraft_configs.sha256'),
                  nullable=True),
        sa.Column('config_hash', sa.String(64), nullable=False),
        sa.Column('created_by', sa.Integer(), nullable=True),
        sa.Column('reason', sa.String(500), nullable=False),
        sa.Column('created_at', sa.DateTime(timezone=True), nullable=False))
    conn = op.get_bind()
    now = dt.datetime.now(dt.UTC)
    for dump_id, sha, by in conn.execute(sa.text(
            "SELECT id, aircraft_sha256, uploaded_by FROM dumps")).all():
        last = conn.execute(sa.text(
            "SELECT config_hash FROM jobs WHERE dump_id = :d ORDER BY created_at DESC"),
            {"d": dump_id}).first()
        conn.execute(sa.text(
            "INSERT INTO dump_configs (dump_id, version, aircraft_sha256, config_hash, "
            "created_by, reason, created_at) VALUES (:d, 1, :a, :h, :b, 'upload', :t)"),
            {"d": dump_id, "a": sha, "h": last[0] if last else "", "b": by, "t": now})


def _jobs() -> None:
    conn = op.get_bind()
    seen = set()
    for job_id, key in conn.execute(sa.text(
            "SELECT id, job_key FROM jobs ORDER BY created_at DESC")).all():
        if key in seen:
            conn.execute(sa.text("UPDATE jobs SET job_key = :k WHERE id = :i"),
                         {"k": f"{key}:earlier:{job_id}", "i": job_id})
        seen.add(key)
    with op.batch_alter_table('jobs') as b:
        b.add_column(sa.Column('aircraft_sha256', sa.String(64), nullable=True))
        b.add_column(sa.Column('config_version', sa.Integer(), nullable=True))
        b.add_column(sa.Column('stages', sa.JSON(), nullable=True))
        b.drop_index('ix_jobs_job_key')
        b.create_unique_constraint('uq_jobs_job_key', ['job_key'])


def _flights() -> None:
    conn = op.get_bind()
    matches = conn.execute(sa.text(
        "SELECT sounding_id, flight_id, distance_km, hours_apart FROM sounding_matches")).all()
    conn.execute(sa.text("DELETE FROM sounding_matches"))
    with op.batch_alter_table('flights') as b:
        b.alter_column('id', type_=sa.String(120), existing_nullable=False)
        b.add_column(sa.Column('source_flight_id', sa.String(40), nullable=True))
        b.add_column(sa.Column('group_id', sa.String(120), nullable=True))
        b.add_column(sa.Column('is_primary', sa.Integer(), nullable=False, server_default='1'))
        b.add_column(sa.Column('duration_s', sa.Float(), nullable=True))
        b.add_column(sa.Column('complete', sa.Integer(), nullable=False, server_default='1'))
    with op.batch_alter_table('results') as b:
        b.alter_column('flight_id', type_=sa.String(120), existing_nullable=False)
    with op.batch_alter_table('sounding_matches') as b:
        b.alter_column('flight_id', type_=sa.String(120), existing_nullable=False)
    new_ids = {}
    for old, dump_id, aircraft in conn.execute(sa.text(
            "SELECT id, dump_id, aircraft FROM flights")).all():
        new = flight_key(aircraft, old, dump_id)
        new_ids[old] = new
        conn.execute(sa.text(
            "UPDATE flights SET id = :n, source_flight_id = :o, group_id = :n WHERE id = :o"),
            {"n": new, "o": old})
        conn.execute(sa.text(
            "UPDATE results SET flight_id = :n WHERE flight_id = :o AND dump_id = :d"),
            {"n": new, "o": old, "d": dump_id})
    # Results of dumps that lost their flight row to another dump's: their own key.
    remapped = set(new_ids.values())
    for res_id, old, dump_id in conn.execute(sa.text(
            "SELECT id, flight_id, dump_id FROM results")).all():
        if old not in remapped:
            aircraft = conn.execute(sa.text("SELECT aircraft FROM flights WHERE id = :n"),
                                    {"n": new_ids.get(old, "")}).scalar() or "aircraft"
            conn.execute(sa.text("UPDATE results SET flight_id = :n WHERE id = :i"),
                         {"n": flight_key(aircraft, old, dump_id), "i": res_id})
    rows = conn.execute(sa.text("SELECT id, utc_start, utc_end FROM flights")).all()
    for fid, start, end in rows:
        if isinstance(start, str):
            start, end = dt.datetime.fromisoformat(start), dt.datetime.fromisoformat(end)
        conn.execute(sa.text("UPDATE flights SET duration_s = :s WHERE id = :i"),
                     {"s": (end - start).total_seconds(), "i": fid})
    with op.batch_alter_table('flights') as b:
        b.alter_column('source_flight_id', existing_type=sa.String(40), nullable=False)
        b.alter_column('group_id', existing_type=sa.String(120), nullable=False)
        b.create_index('ix_flights_group_id', ['group_id'])
        b.create_index('ix_flights_dump_source', ['dump_id', 'source_flight_id'], unique=True)
    for snd, old, dist, hours in matches:
        if old in new_ids:
            conn.execute(sa.text(
                "INSERT INTO sounding_matches (sounding_id, flight_id, distance_km, "
                "hours_apart) VALUES (:s, :f, :d, :h)"),
                {"s": snd, "f": new_ids[old], "d": dist, "h": hours})


def upgrade() -> None:
    _dumps_and_configs()
    _jobs()
    _flights()


def downgrade() -> None:
    raise NotImplementedError("0002 changes flight keys; restore the catalog from a backup "
                              "taken before the upgrade")
