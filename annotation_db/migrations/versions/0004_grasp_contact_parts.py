"""Functional parts per contact: grasps.contact_parts (the object's functional part each contact lies on).

Rows stored before this revision get ``[]`` (no part known); readers give them ``""`` per contact.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("grasps", schema=None) as batch_op:
        batch_op.add_column(sa.Column("contact_parts", sa.JSON(), nullable=False, server_default="[]"))


def downgrade() -> None:
    with op.batch_alter_table("grasps", schema=None) as batch_op:
        batch_op.drop_column("contact_parts")
