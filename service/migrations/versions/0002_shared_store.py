"""A store every process can reach: artifacts as content-addressed rows, the closed loop's state per plan,
and which runner owns a job.

Artifact files of a data directory written by revision 0001 (``artifacts/ab/abcd....bin``) are read,
verified against their name and copied into the table; the files are left in place (a downgrade or a
backup can still use them) and no longer read.

Revision ID: 0002
Revises: 0001
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import sqlalchemy as sa
from alembic import context, op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "artifacts",
        sa.Column("sha256", sa.Text, primary_key=True),
        sa.Column("size", sa.BigInteger, nullable=False),
        sa.Column("data", sa.LargeBinary, nullable=False),
        sa.Column("created_at", sa.Double, nullable=False),
    )
    op.create_table(
        "plan_states",
        sa.Column("plan_id", sa.Text, primary_key=True),
        sa.Column("version", sa.BigInteger, nullable=False),
        sa.Column("state", sa.Text, nullable=False),
        sa.Column("updated_at", sa.Double, nullable=False),
    )
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("runner", sa.Text, nullable=False, server_default="local"))

    data_dir = context.config.attributes.get("data_dir")
    if data_dir is None:
        return
    conn = op.get_bind()
    wanted = {r[0] for r in conn.execute(sa.text("SELECT DISTINCT sha256 FROM models WHERE sha256 IS NOT NULL"))}
    table = sa.table("artifacts", sa.column("sha256"), sa.column("size"), sa.column("data"), sa.column("created_at"))
    for sha in sorted(wanted):
        path = Path(data_dir) / "artifacts" / sha[:2] / f"{sha}.bin"
        try:
            data = path.read_bytes()
        except OSError:
            continue  # missing: the model will be found corrupt when first used, as before
        if hashlib.sha256(data).hexdigest() == sha:
            conn.execute(table.insert().values(sha256=sha, size=len(data), data=data, created_at=time.time()))


def downgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("runner")
    op.drop_table("plan_states")
    op.drop_table("artifacts")
