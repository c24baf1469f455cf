"""The initial schema: maps, sessions, keyframes, frames, idempotency records.

Revision ID: 0001
Revises:
Create Date: 2026-12-12
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# Frozen copies of the column types of app.db (a revision must not change when the models do).
ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
TIMESTAMP = sa.DateTime(timezone=True)
NAME = sa.String(200)
VERSION = sa.String(100)
KEY = sa.String(255)
AUTOINCREMENT = {"sqlite_autoincrement": True}  # SQLite must never reuse an id


def upgrade() -> None:
    op.create_table(
        "maps",
        sa.Column("id", ID, primary_key=True),
        sa.Column("name", NAME, nullable=False),
        sa.Column("description", sa.Text(), nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("encoder_version", VERSION, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_maps"),
        sa.UniqueConstraint("name", name="uq_maps_name"),
        **AUTOINCREMENT,
    )
    op.create_table(
        "sessions",
        sa.Column("id", ID, primary_key=True),
        sa.Column("map_id", ID, nullable=False),
        sa.Column("vehicle_id", NAME, nullable=False),
        sa.Column("fx", sa.Double(), nullable=False),
        sa.Column("fy", sa.Double(), nullable=False),
        sa.Column("cx", sa.Double(), nullable=False),
        sa.Column("cy", sa.Double(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("mount_height_m", sa.Double(), nullable=True),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("t_map_session", sa.LargeBinary(), nullable=False),
        sa.Column("next_index", sa.Integer(), nullable=False),
        sa.Column("closed", sa.Boolean(), nullable=False),
        sa.Column("tail_image", sa.LargeBinary(), nullable=True),
        sa.Column("tail_pose", sa.LargeBinary(), nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_sessions"),
        sa.ForeignKeyConstraint(["map_id"], ["maps.id"], name="fk_sessions_map_id_maps", ondelete="CASCADE"),
        sa.CheckConstraint("width > 0 AND height > 0", name="ck_sessions_image_size_positive"),
        sa.CheckConstraint("next_index >= 0", name="ck_sessions_next_index_non_negative"),
        sa.CheckConstraint("length(t_map_session) = 96", name="ck_sessions_t_map_session_is_3x4_f64"),
        sa.CheckConstraint("tail_pose IS NULL OR length(tail_pose) = 96", name="ck_sessions_tail_pose_is_3x4_f64"),
        **AUTOINCREMENT,
    )
    op.create_index("ix_sessions_map_id", "sessions", ["map_id"])
    op.create_table(
        "keyframes",
        sa.Column("id", ID, primary_key=True),
        sa.Column("map_id", ID, nullable=False),
        sa.Column("session_id", ID, nullable=False),
        sa.Column("frame_index", sa.Integer(), nullable=False),
        sa.Column("timestamp", sa.Double(), nullable=False),
        sa.Column("pose", sa.LargeBinary(), nullable=False),
        sa.Column("embedding", sa.LargeBinary(), nullable=False),
        sa.Column("embedding_dim", sa.Integer(), nullable=False),
        sa.Column("image_jpeg", sa.LargeBinary(), nullable=False),
        sa.Column("encoder_version", VERSION, nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_keyframes"),
        sa.ForeignKeyConstraint(["map_id"], ["maps.id"], name="fk_keyframes_map_id_maps", ondelete="CASCADE"),
        sa.ForeignKeyConstraint(
            ["session_id"], ["sessions.id"], name="fk_keyframes_session_id_sessions", ondelete="CASCADE"
        ),
        sa.UniqueConstraint("session_id", "frame_index", name="uq_keyframes_session_id_frame_index"),
        sa.CheckConstraint("embedding_dim > 0", name="ck_keyframes_embedding_dim_positive"),
        sa.CheckConstraint("length(embedding) = 4 * embedding_dim", name="ck_keyframes_embedding_is_f32_of_dim"),
        sa.CheckConstraint("length(pose) = 96", name="ck_keyframes_pose_is_3x4_f64"),
        **AUTOINCREMENT,
    )
    op.create_index("ix_keyframes_map_id_id", "keyframes", ["map_id", "id"])
    op.create_index("ix_keyframes_session_id", "keyframes", ["session_id"])
    op.create_table(
        "frames",
        sa.Column("id", ID, primary_key=True),
        sa.Column("session_id", ID, nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("timestamp", sa.Double(), nullable=False),
        sa.Column("pose", sa.LargeBinary(), nullable=False),
        sa.Column("keyframe_id", ID, nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_frames"),
        sa.ForeignKeyConstraint(
            ["session_id"], ["sessions.id"], name="fk_frames_session_id_sessions", ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["keyframe_id"], ["keyframes.id"], name="fk_frames_keyframe_id_keyframes", ondelete="SET NULL"
        ),
        sa.UniqueConstraint("session_id", "index", name="uq_frames_session_id_index"),
        sa.CheckConstraint('"index" >= 0', name="ck_frames_index_non_negative"),
        sa.CheckConstraint("length(pose) = 96", name="ck_frames_pose_is_3x4_f64"),
        **AUTOINCREMENT,
    )
    op.create_index("ix_frames_keyframe_id", "frames", ["keyframe_id"])
    op.create_table(
        "idempotency_records",
        sa.Column("id", ID, primary_key=True),
        sa.Column("scope", KEY, nullable=False),
        sa.Column("key", KEY, nullable=False),
        sa.Column("request_hash", sa.String(128), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("response_json", sa.Text(), nullable=True),
        sa.Column("status_code", sa.Integer(), nullable=True),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.Column("completed_at", TIMESTAMP, nullable=True),
        sa.PrimaryKeyConstraint("id", name="pk_idempotency_records"),
        sa.UniqueConstraint("scope", "key", name="uq_idempotency_records_scope_key"),
        sa.CheckConstraint("status IN ('in_flight', 'completed')", name="ck_idempotency_records_status_known"),
        sa.CheckConstraint(
            "status <> 'completed' OR (status_code IS NOT NULL AND completed_at IS NOT NULL)",
            name="ck_idempotency_records_completed_has_response",
        ),
        **AUTOINCREMENT,
    )


def downgrade() -> None:
    op.drop_table("idempotency_records")
    op.drop_index("ix_frames_keyframe_id", table_name="frames")
    op.drop_table("frames")
    op.drop_index("ix_keyframes_session_id", table_name="keyframes")
    op.drop_index("ix_keyframes_map_id_id", table_name="keyframes")
    op.drop_table("keyframes")
    op.drop_index("ix_sessions_map_id", table_name="sessions")
    op.drop_table("sessions")
    op.drop_table("maps")
