"""Grasp provenance and names: grasps.source_ref (unique per source: a file is imported once), human_angle_names.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("grasps", schema=None) as batch_op:
        batch_op.add_column(sa.Column("source_ref", sa.String(length=300), nullable=True))
        batch_op.add_column(sa.Column("human_angle_names", sa.JSON(), nullable=False, server_default="[]"))
        batch_op.create_index(
            "uq_grasps_source_ref",
            ["source", "source_ref"],
            unique=True,
            sqlite_where=sa.text("source_ref IS NOT NULL"),
            postgresql_where=sa.text("source_ref IS NOT NULL"),
        )


def downgrade() -> None:
    with op.batch_alter_table("grasps", schema=None) as batch_op:
        batch_op.drop_index("uq_grasps_source_ref")
        batch_op.drop_column("human_angle_names")
        batch_op.drop_column("source_ref")
