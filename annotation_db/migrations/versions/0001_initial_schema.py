"""Initial schema: users, tokens, files, hands, calibrations, objects, sessions, grasps, reviews, audit log.

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-14
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "categories",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=120), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_categories")),
        sa.UniqueConstraint("name", name=op.f("uq_categories_name")),
    )
    op.create_table(
        "files",
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("size", sa.BigInteger(), nullable=False),
        sa.Column("media_type", sa.String(length=100), nullable=False),
        sa.Column("original_name", sa.String(length=255), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("sha256", name=op.f("pk_files")),
    )
    op.create_table(
        "users",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=120), nullable=False),
        sa.Column("role", sa.String(length=16), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("role IN ('admin', 'reviewer', 'annotator')", name=op.f("ck_users_role")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_users")),
        sa.UniqueConstraint("name", name=op.f("uq_users_name")),
    )
    op.create_table(
        "api_tokens",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("label", sa.String(length=120), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("revoked_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["user_id"], ["users.id"], name=op.f("fk_api_tokens_user_id_users"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_api_tokens")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_api_tokens_token_hash")),
    )
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_api_tokens_user_id"), ["user_id"], unique=False)

    op.create_table(
        "audit_log",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("actor_id", sa.Integer(), nullable=True),
        sa.Column("action", sa.String(length=64), nullable=False),
        sa.Column("target_type", sa.String(length=64), nullable=False),
        sa.Column("target_id", sa.String(length=200), nullable=False),
        sa.Column("detail", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["actor_id"], ["users.id"], name=op.f("fk_audit_log_actor_id_users"), ondelete="SET NULL"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_audit_log")),
    )
    with op.batch_alter_table("audit_log", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_audit_log_action"), ["action"], unique=False)

    op.create_table(
        "hands",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=120), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("handedness", sa.String(length=8), nullable=False),
        sa.Column("joint_names", sa.JSON(), nullable=False),
        sa.Column("actuator_names", sa.JSON(), nullable=False),
        sa.Column("description", sa.JSON(), nullable=False),
        sa.Column("model_sha256", sa.String(length=64), nullable=True),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["model_sha256"], ["files.sha256"], name=op.f("fk_hands_model_sha256_files")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_hands")),
        sa.UniqueConstraint("name", name=op.f("uq_hands_name")),
    )
    op.create_table(
        "objects",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("category_id", sa.Integer(), nullable=False),
        sa.Column("scale", sa.Float(precision=53), nullable=False),
        sa.Column("mesh_sha256", sa.String(length=64), nullable=True),
        sa.Column("mesh_name", sa.String(length=255), nullable=True),
        sa.Column("split", sa.String(length=8), nullable=True),
        sa.Column("meta", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("split IS NULL OR split IN ('train', 'test')", name=op.f("ck_objects_split")),
        sa.CheckConstraint("scale > 0", name=op.f("ck_objects_scale_positive")),
        sa.ForeignKeyConstraint(
            ["category_id"], ["categories.id"], name=op.f("fk_objects_category_id_categories")
        ),
        sa.ForeignKeyConstraint(["mesh_sha256"], ["files.sha256"], name=op.f("fk_objects_mesh_sha256_files")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_objects")),
        sa.UniqueConstraint("name", name=op.f("uq_objects_name")),
    )
    with op.batch_alter_table("objects", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_objects_category_id"), ["category_id"], unique=False)

    op.create_table(
        "calibrations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("hand_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.Column("sample_count", sa.Integer(), nullable=False),
        sa.Column("residual", sa.Float(precision=53), nullable=True),
        sa.Column("author_id", sa.Integer(), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("version >= 1", name=op.f("ck_calibrations_version_positive")),
        sa.ForeignKeyConstraint(
            ["author_id"], ["users.id"], name=op.f("fk_calibrations_author_id_users"), ondelete="SET NULL"
        ),
        sa.ForeignKeyConstraint(
            ["hand_id"], ["hands.id"], name=op.f("fk_calibrations_hand_id_hands"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_calibrations")),
        sa.UniqueConstraint("hand_id", "version", name=op.f("uq_calibrations_hand_id_version")),
    )
    with op.batch_alter_table("calibrations", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_calibrations_hand_id"), ["hand_id"], unique=False)
        batch_op.create_index(
            "uq_calibrations_one_active",
            ["hand_id"],
            unique=True,
            sqlite_where=sa.text("active"),
            postgresql_where=sa.text("active"),
        )

    op.create_table(
        "hand_files",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("hand_id", sa.Integer(), nullable=False),
        sa.Column("path", sa.String(length=500), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.ForeignKeyConstraint(
            ["hand_id"], ["hands.id"], name=op.f("fk_hand_files_hand_id_hands"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(["sha256"], ["files.sha256"], name=op.f("fk_hand_files_sha256_files")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_hand_files")),
        sa.UniqueConstraint("hand_id", "path", name=op.f("uq_hand_files_hand_id_path")),
    )
    with op.batch_alter_table("hand_files", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_hand_files_hand_id"), ["hand_id"], unique=False)

    op.create_table(
        "sessions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("hand_id", sa.Integer(), nullable=False),
        sa.Column("object_id", sa.Integer(), nullable=False),
        sa.Column("calibration_id", sa.Integer(), nullable=True),
        sa.Column("mode", sa.String(length=32), nullable=False),
        sa.Column("meta", sa.JSON(), nullable=False),
        sa.Column("started_at", sa.DateTime(), nullable=False),
        sa.Column("ended_at", sa.DateTime(), nullable=True),
        sa.ForeignKeyConstraint(
            ["calibration_id"], ["calibrations.id"], name=op.f("fk_sessions_calibration_id_calibrations")
        ),
        sa.ForeignKeyConstraint(["hand_id"], ["hands.id"], name=op.f("fk_sessions_hand_id_hands")),
        sa.ForeignKeyConstraint(["object_id"], ["objects.id"], name=op.f("fk_sessions_object_id_objects")),
        sa.ForeignKeyConstraint(["user_id"], ["users.id"], name=op.f("fk_sessions_user_id_users")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_sessions")),
    )
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_sessions_user_id"), ["user_id"], unique=False)

    op.create_table(
        "grasps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.Integer(), nullable=True),
        sa.Column("hand_id", sa.Integer(), nullable=False),
        sa.Column("hand_version", sa.Integer(), nullable=False),
        sa.Column("calibration_version", sa.Integer(), nullable=False),
        sa.Column("object_id", sa.Integer(), nullable=False),
        sa.Column("object_scale", sa.Float(precision=53), nullable=False),
        sa.Column("source", sa.String(length=32), nullable=False),
        sa.Column("pose_frame", sa.String(length=64), nullable=False),
        sa.Column("base_pos", sa.LargeBinary(), nullable=False),
        sa.Column("base_quat_wxyz", sa.LargeBinary(), nullable=False),
        sa.Column("joint_names", sa.JSON(), nullable=False),
        sa.Column("joint_values", sa.LargeBinary(), nullable=False),
        sa.Column("actuator_names", sa.JSON(), nullable=False),
        sa.Column("actuator_values", sa.LargeBinary(), nullable=False),
        sa.Column("human_keypoints", sa.LargeBinary(), nullable=True),
        sa.Column("human_angles", sa.LargeBinary(), nullable=True),
        sa.Column("handedness", sa.String(length=8), nullable=True),
        sa.Column("contacts", sa.LargeBinary(), nullable=False),
        sa.Column("contact_bodies", sa.JSON(), nullable=False),
        sa.Column("contact_fingers", sa.JSON(), nullable=False),
        sa.Column("force_closure", sa.Boolean(), nullable=True),
        sa.Column("epsilon", sa.Float(precision=53), nullable=True),
        sa.Column("torque_length", sa.Float(precision=53), nullable=True),
        sa.Column("quality_params", sa.JSON(), nullable=False),
        sa.Column("penetration", sa.Float(precision=53), nullable=True),
        sa.Column("lift_passed", sa.Boolean(), nullable=True),
        sa.Column("lift_translation_m", sa.Float(precision=53), nullable=True),
        sa.Column("lift_rotation_deg", sa.Float(precision=53), nullable=True),
        sa.Column("lift_params", sa.JSON(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("annotator_id", sa.Integer(), nullable=True),
        sa.Column("reviewer_id", sa.Integer(), nullable=True),
        sa.Column("meta", sa.JSON(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("updated_at", sa.DateTime(), nullable=False),
        sa.Column("reviewed_at", sa.DateTime(), nullable=True),
        sa.CheckConstraint(
            "status IN ('pending', 'accepted', 'rejected', 'imported')", name=op.f("ck_grasps_status")
        ),
        sa.CheckConstraint("object_scale > 0", name=op.f("ck_grasps_object_scale_positive")),
        sa.CheckConstraint("version >= 1", name=op.f("ck_grasps_version_positive")),
        sa.ForeignKeyConstraint(["annotator_id"], ["users.id"], name=op.f("fk_grasps_annotator_id_users")),
        sa.ForeignKeyConstraint(["hand_id"], ["hands.id"], name=op.f("fk_grasps_hand_id_hands")),
        sa.ForeignKeyConstraint(["object_id"], ["objects.id"], name=op.f("fk_grasps_object_id_objects")),
        sa.ForeignKeyConstraint(["reviewer_id"], ["users.id"], name=op.f("fk_grasps_reviewer_id_users")),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.id"], name=op.f("fk_grasps_session_id_sessions")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_grasps")),
    )
    with op.batch_alter_table("grasps", schema=None) as batch_op:
        batch_op.create_index("ix_grasps_hand_status", ["hand_id", "status"], unique=False)
        batch_op.create_index("ix_grasps_object", ["object_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_grasps_session_id"), ["session_id"], unique=False)

    op.create_table(
        "reviews",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("grasp_id", sa.Integer(), nullable=False),
        sa.Column("reviewer_id", sa.Integer(), nullable=False),
        sa.Column("decision", sa.String(length=8), nullable=False),
        sa.Column("note", sa.Text(), nullable=False),
        sa.Column("grasp_version", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.CheckConstraint("decision IN ('accept', 'reject')", name=op.f("ck_reviews_decision")),
        sa.ForeignKeyConstraint(
            ["grasp_id"], ["grasps.id"], name=op.f("fk_reviews_grasp_id_grasps"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(["reviewer_id"], ["users.id"], name=op.f("fk_reviews_reviewer_id_users")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_reviews")),
        sa.UniqueConstraint("grasp_id", "grasp_version", name=op.f("uq_reviews_grasp_id_grasp_version")),
    )
    with op.batch_alter_table("reviews", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_reviews_grasp_id"), ["grasp_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("reviews", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_reviews_grasp_id"))

    op.drop_table("reviews")
    with op.batch_alter_table("grasps", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_grasps_session_id"))
        batch_op.drop_index("ix_grasps_object")
        batch_op.drop_index("ix_grasps_hand_status")

    op.drop_table("grasps")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_sessions_user_id"))

    op.drop_table("sessions")
    with op.batch_alter_table("hand_files", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_hand_files_hand_id"))

    op.drop_table("hand_files")
    with op.batch_alter_table("calibrations", schema=None) as batch_op:
        batch_op.drop_index(
            "uq_calibrations_one_active", sqlite_where=sa.text("active"), postgresql_where=sa.text("active")
        )
        batch_op.drop_index(batch_op.f("ix_calibrations_hand_id"))

    op.drop_table("calibrations")
    with op.batch_alter_table("objects", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_objects_category_id"))

    op.drop_table("objects")
    op.drop_table("hands")
    with op.batch_alter_table("audit_log", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_audit_log_action"))

    op.drop_table("audit_log")
    with op.batch_alter_table("api_tokens", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_api_tokens_user_id"))

    op.drop_table("api_tokens")
    op.drop_table("users")
    op.drop_table("files")
    op.drop_table("categories")
