"""The shared map: raw VO poses beside optimised ones, the pose graph's edges, the worker's state.

- ``keyframes.pose_session``: the raw VO pose in the session frame (filled from the frame the
  keyframe was made from; an imported keyframe, which has no frame, takes its map pose);
- ``sessions.aligned``: the first session of each map is the map's frame and aligned;
- ``maps.revision`` and ``maps.optimised_at``;
- ``graph_edges`` and ``map_builder_state``.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

ID = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
TIMESTAMP = sa.DateTime(timezone=True)
NAME = sa.String(200)
AUTOINCREMENT = {"sqlite_autoincrement": True}


def upgrade() -> None:
    with op.batch_alter_table("maps", table_kwargs=AUTOINCREMENT) as batch:
        batch.add_column(sa.Column("revision", sa.Integer(), nullable=False, server_default="0"))
        batch.add_column(sa.Column("optimised_at", TIMESTAMP, nullable=True))
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.add_column(sa.Column("aligned", sa.Boolean(), nullable=False, server_default=sa.false()))
    op.execute("UPDATE sessions SET aligned = TRUE WHERE id IN (SELECT min(s.id) FROM sessions s GROUP BY s.map_id)")
    with op.batch_alter_table("keyframes", table_kwargs=AUTOINCREMENT) as batch:
        batch.add_column(sa.Column("pose_session", sa.LargeBinary(), nullable=True))
    op.execute(
        "UPDATE keyframes SET pose_session = COALESCE("
        "(SELECT f.pose FROM frames f WHERE f.keyframe_id = keyframes.id), keyframes.pose)"
    )
    with op.batch_alter_table("keyframes", table_kwargs=AUTOINCREMENT) as batch:
        batch.alter_column("pose_session", existing_type=sa.LargeBinary(), nullable=False)
        batch.create_check_constraint("pose_session_is_3x4_f64", "length(pose_session) = 96")
    op.create_table(
        "graph_edges",
        sa.Column("id", ID, primary_key=True),
        sa.Column("map_id", ID, nullable=False),
        sa.Column("kind", sa.String(16), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("source_id", ID, nullable=False),
        sa.Column("target_id", ID, nullable=False),
        sa.Column("t", sa.LargeBinary(), nullable=False),
        sa.Column("sigmas", sa.LargeBinary(), nullable=False),
        sa.Column("stats", sa.Text(), nullable=False),
        sa.Column("created_at", TIMESTAMP, nullable=False),
        sa.PrimaryKeyConstraint("id", name="pk_graph_edges"),
        sa.ForeignKeyConstraint(["map_id"], ["maps.id"], name="fk_graph_edges_map_id_maps", ondelete="CASCADE"),
        sa.ForeignKeyConstraint(
            ["source_id"], ["keyframes.id"], name="fk_graph_edges_source_id_keyframes", ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["target_id"], ["keyframes.id"], name="fk_graph_edges_target_id_keyframes", ondelete="CASCADE"
        ),
        sa.UniqueConstraint("source_id", "target_id", "kind", name="uq_graph_edges_source_id_target_id_kind"),
        sa.CheckConstraint("kind IN ('odometry', 'loop', 'inter_session')", name="ck_graph_edges_kind_known"),
        sa.CheckConstraint("status IN ('accepted', 'pending', 'outlier')", name="ck_graph_edges_status_known"),
        sa.CheckConstraint("length(t) = 96", name="ck_graph_edges_t_is_3x4_f64"),
        sa.CheckConstraint("length(sigmas) = 48", name="ck_graph_edges_sigmas_are_6_f64"),
        **AUTOINCREMENT,
    )
    op.create_index("ix_graph_edges_map_id_id", "graph_edges", ["map_id", "id"])
    op.create_index("ix_graph_edges_source_id", "graph_edges", ["source_id"])
    op.create_index("ix_graph_edges_target_id", "graph_edges", ["target_id"])
    op.create_table(
        "map_builder_state",
        sa.Column("map_id", ID, nullable=False),
        sa.Column("keyframe_hwm", ID, nullable=False),
        sa.Column("lease_owner", NAME, nullable=True),
        sa.Column("lease_until", TIMESTAMP, nullable=True),
        sa.Column("lease_token", sa.Integer(), nullable=False),
        sa.Column("needs_optimise", sa.Boolean(), nullable=False, server_default=sa.false()),
        sa.Column("updated_at", TIMESTAMP, nullable=False),
        sa.PrimaryKeyConstraint("map_id", name="pk_map_builder_state"),
        sa.ForeignKeyConstraint(["map_id"], ["maps.id"], name="fk_map_builder_state_map_id_maps", ondelete="CASCADE"),
    )


def downgrade() -> None:
    op.drop_table("map_builder_state")
    op.drop_index("ix_graph_edges_target_id", table_name="graph_edges")
    op.drop_index("ix_graph_edges_source_id", table_name="graph_edges")
    op.drop_index("ix_graph_edges_map_id_id", table_name="graph_edges")
    op.drop_table("graph_edges")
    with op.batch_alter_table("keyframes", table_kwargs=AUTOINCREMENT) as batch:
        batch.drop_constraint("pose_session_is_3x4_f64", type_="check")
        batch.drop_column("pose_session")
    with op.batch_alter_table("sessions", table_kwargs=AUTOINCREMENT) as batch:
        batch.drop_column("aligned")
    with op.batch_alter_table("maps", table_kwargs=AUTOINCREMENT) as batch:
        batch.drop_column("optimised_at")
        batch.drop_column("revision")
